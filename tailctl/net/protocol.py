"""Wire protocol v1 (DESIGN §4): pure encode/decode of tailctl's UDP datagrams.

Every datagram is a 20-byte little-endian header, a payload whose size follows from
``kind`` and ``count``, and, when a key is configured, a 16-byte tag::

    offset size field
    0      4    magic     b"TLCT"
    4      1    version   u8 = 1
    5      1    kind      u8 (`Kind`)
    6      2    count     u16: samples in the payload (bytes for STATUS_REPLY)
    8      4    seq       u32: per-sender counter, +1 per datagram, wraps
    12     8    stamp_us  u64: sender clock in µs (CLOCK_REALTIME recommended)
    20     ...  payload   (see `Kind`)
    end-16 16   tag       HMAC-SHA256(key, header + payload)[:16], only with a key

Kinds 1–5 go to the daemon, 16 comes from it. Kinds 17–19 are v1 extensions (docs/protocol.md):
a STATUS request (17, empty) answered by a STATUS_REPLY (18, ``count`` bytes of
UTF-8 JSON) to the requesting address, and SUBSCRIBE (19, empty) that has the daemon stream
TELEMETRY to the sender's address for a while. A datagram never exceeds `MAX_DATAGRAM`.

`decode` raises `ProtocolError` whose ``reason`` is one short machine-readable word from
`REASONS`, the same words the gate counts drops under. Without a key, a trailing tag is
accepted and ignored, so a signing sender still talks to an unsigned daemon.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np

MAGIC = b"TLCT"
VERSION = 1
HEADER = struct.Struct("<4sBBHIQ")
HEADER_SIZE = HEADER.size  # 20
TAG_SIZE = 16
MAX_DATAGRAM = 1472  # one Ethernet frame of UDP/IPv4 payload: never fragmented
N_CHANNELS = 10
SEQ_MOD = 1 << 32


class Kind(IntEnum):
    TARGET = 1  # count × (y f32, z f32) mm; sample i applies at now + i·tick
    TORSO = 2  # count × (yaw f32, pitch f32) degrees
    COMMAND = 3  # count = 1, u32 `Command`
    MOCAP = 4  # count × (y f32, z f32) mm, measured end-point
    PRESSURE = 5  # count × 10 f32 kPa abs set-points, bypassing PPC
    TARGET_WORLD = 6  # count × (y f32, z f32) mm, world frame: composed with TORSO
    TELEMETRY = 16  # count = 1, `TELEMETRY` record, daemon → subscribers
    STATUS = 17  # count = 0: ask for counters
    STATUS_REPLY = 18  # count = n bytes of UTF-8 JSON
    SUBSCRIBE = 19  # count = 0: stream telemetry to my address


class Command(IntEnum):
    HOLD = 0
    RESUME = 1
    SAFE = 2  # all valves shut
    VENT = 3  # bleed to ambient
    NEUTRAL = 4  # go to the rest pose


#: Daemon states in TELEMETRY ``state`` (the codes of `tailctl.control.safety.State`).
STATE_NAMES = ("INIT", "IDLE", "RUN", "HOLD", "SAFE", "VENT")

#: Why a datagram was dropped: decode errors here, policy ones in `tailctl.net.gate`.
REASONS = (
    "too_short",
    "too_long",
    "bad_magic",
    "bad_version",
    "bad_kind",
    "bad_count",
    "bad_length",
    "missing_tag",
    "bad_tag",
    "bad_command",
    "bad_json",
    "not_finite",
)

# Floats per sample for the array kinds.
_WIDTH = {
    Kind.TARGET: 2,
    Kind.TORSO: 2,
    Kind.MOCAP: 2,
    Kind.PRESSURE: N_CHANNELS,
    Kind.TARGET_WORLD: 2,
}
_F32 = np.dtype("<f4")

#: TELEMETRY payload (144 bytes, one record, count = 1):
#:
#: ======  ====  ==============  =================================================
#: offset  size  field           meaning
#: ======  ====  ==============  =================================================
#: 0       8     tick            u64 tick number since start
#: 8       1     state           u8 index into `STATE_NAMES`
#: 9       1     flags           u8 `TelemetryFlag` bits
#: 10      2     target_age_ms   u16 age of the newest target/set-point data (65535 = none)
#: 12      4     valve_bits      u32: bit k inflate valve k open, bit 10+k deflate k open
#: 16      40    measured_kpa    10 × f32 kPa abs (NaN where the read failed)
#: 56      40    setpoint_kpa    10 × f32 kPa abs
#: 96      8     target          (y, z) f32 mm (NaN when none)
#: 104     8     estimate        (y, z) f32 mm, FK-estimated end-point (NaN when none)
#: 112     4     lateness_us     f32 this tick's start after its deadline, µs
#: 116     4     overruns        u32 ticks skipped since start
#: 120     4     net_drops       u32 datagrams dropped by the gate since start
#: 124     20    reason          ASCII, NUL-padded: why the current state was entered
#: ======  ====  ==============  =================================================
TELEMETRY = struct.Struct("<QBBHI10f10f2f2ffII20s")
REASON_SIZE = 20


class TelemetryFlag(IntEnum):
    TARGET_STALE = 1
    SENSOR_FAULT = 2
    BUS_ERROR = 4
    PPC_ACTIVE = 8  # set-points come from PPC, not from PRESSURE datagrams
    FEEDBACK_ESTIMATE = 16  # the PPC's aims are corrected from the FK estimate
    FEEDBACK_MOCAP = 32  # … from mocap frames


class ProtocolError(ValueError):
    """A datagram that is not valid protocol v1; ``reason`` is one of `REASONS`."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclass(frozen=True)
class Telemetry:
    tick: int
    state: int
    flags: int
    target_age_ms: int
    valve_bits: int
    measured_kpa: np.ndarray  # (10,) float
    setpoint_kpa: np.ndarray  # (10,) float
    target: tuple[float, float]
    estimate: tuple[float, float]
    lateness_us: float
    overruns: int
    net_drops: int
    reason: str

    @property
    def state_name(self) -> str:
        return STATE_NAMES[self.state] if self.state < len(STATE_NAMES) else f"?{self.state}"


Body = np.ndarray | Command | Telemetry | dict[str, Any] | None


@dataclass(frozen=True)
class Message:
    """A decoded datagram. ``body`` by kind: float32 array ``(count, width)`` for kinds 1, 2,
    4, 5; `Command`; `Telemetry`; dict for STATUS_REPLY; None for STATUS and SUBSCRIBE."""

    kind: Kind
    seq: int
    stamp_us: int
    body: Body
    tag: bytes | None = None


def max_count(kind: Kind, signed: bool = True) -> int:
    """Largest ``count`` of an array kind that fits one datagram (TARGET: 179 signed)."""
    room = MAX_DATAGRAM - HEADER_SIZE - (TAG_SIZE if signed else 0)
    return room // (4 * _WIDTH[kind])


def sign(key: bytes, message: bytes) -> bytes:
    return hmac.new(key, message, hashlib.sha256).digest()[:TAG_SIZE]


def _frame(
    kind: Kind, count: int, payload: bytes, seq: int, stamp_us: int, key: bytes | None
) -> bytes:
    header = HEADER.pack(MAGIC, VERSION, kind, count, seq % SEQ_MOD, stamp_us % (1 << 64))
    data = header + payload
    if key is not None:
        data += sign(key, data)
    if len(data) > MAX_DATAGRAM:
        raise ProtocolError("too_long", f"{len(data)} bytes > {MAX_DATAGRAM}")
    return data


def encode_samples(
    kind: Kind,
    samples: np.ndarray | Sequence[Sequence[float]],
    seq: int,
    stamp_us: int,
    key: bytes | None = None,
) -> bytes:
    """TARGET, TORSO, MOCAP or PRESSURE: rows of 2 (or 10) floats, sent as float32."""
    width = _WIDTH[Kind(kind)]
    rows = np.asarray(samples, dtype=_F32).reshape(-1, width)
    if not 1 <= len(rows) <= 0xFFFF:
        raise ProtocolError("bad_count", f"{len(rows)} samples")
    return _frame(Kind(kind), len(rows), rows.tobytes(), seq, stamp_us, key)


def encode_command(command: Command, seq: int, stamp_us: int, key: bytes | None = None) -> bytes:
    return _frame(Kind.COMMAND, 1, struct.pack("<I", Command(command)), seq, stamp_us, key)


def encode_request(kind: Kind, seq: int, stamp_us: int, key: bytes | None = None) -> bytes:
    """STATUS or SUBSCRIBE: header only."""
    if kind not in (Kind.STATUS, Kind.SUBSCRIBE):
        raise ProtocolError("bad_kind", f"{kind!r} is not a request")
    return _frame(Kind(kind), 0, b"", seq, stamp_us, key)


def encode_status_reply(
    status: dict[str, Any], seq: int, stamp_us: int, key: bytes | None = None
) -> bytes:
    """JSON counters; raises ProtocolError("too_long") if they don't fit one datagram."""
    payload = json.dumps(status, separators=(",", ":"), default=_json_default).encode()
    return _frame(Kind.STATUS_REPLY, len(payload), payload, seq, stamp_us, key)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def encode_telemetry(t: Telemetry, seq: int, stamp_us: int, key: bytes | None = None) -> bytes:
    payload = TELEMETRY.pack(
        t.tick % (1 << 64),
        t.state,
        t.flags,
        min(max(int(t.target_age_ms), 0), 0xFFFF),
        t.valve_bits,
        *np.asarray(t.measured_kpa, dtype=float).reshape(N_CHANNELS),
        *np.asarray(t.setpoint_kpa, dtype=float).reshape(N_CHANNELS),
        *t.target,
        *t.estimate,
        t.lateness_us,
        t.overruns % SEQ_MOD,
        t.net_drops % SEQ_MOD,
        t.reason.encode("ascii", "replace")[:REASON_SIZE],
    )
    return _frame(Kind.TELEMETRY, 1, payload, seq, stamp_us, key)


def peek_header(data: bytes) -> tuple[Kind, int, int, int]:
    """``(kind, count, seq, stamp_us)`` after checking size, magic, version and kind."""
    if len(data) < HEADER_SIZE:
        raise ProtocolError("too_short", f"{len(data)} bytes")
    if len(data) > MAX_DATAGRAM:
        raise ProtocolError("too_long", f"{len(data)} bytes")
    magic, version, kind, count, seq, stamp = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError("bad_magic")
    if version != VERSION:
        raise ProtocolError("bad_version", str(version))
    try:
        return Kind(kind), count, seq, stamp
    except ValueError:
        raise ProtocolError("bad_kind", str(kind)) from None


def payload_size(kind: Kind, count: int) -> int:
    """Bytes of payload a header announces, or ProtocolError("bad_count")."""
    if kind in _WIDTH:
        if count < 1:
            raise ProtocolError("bad_count", "no samples")
        return count * 4 * _WIDTH[kind]
    if kind is Kind.COMMAND:
        if count != 1:
            raise ProtocolError("bad_count", f"COMMAND count {count}")
        return 4
    if kind is Kind.TELEMETRY:
        if count != 1:
            raise ProtocolError("bad_count", f"TELEMETRY count {count}")
        return TELEMETRY.size
    if kind is Kind.STATUS_REPLY:
        return count
    if count != 0:
        raise ProtocolError("bad_count", f"{kind.name} count {count}")
    return 0


def decode(data: bytes, key: bytes | None = None) -> Message:
    """Parse and, with ``key``, authenticate one datagram; ProtocolError on anything wrong."""
    kind, count, seq, stamp = peek_header(data)
    size = HEADER_SIZE + payload_size(kind, count)
    tag: bytes | None = None
    if len(data) == size + TAG_SIZE:
        tag = bytes(data[size:])
    elif len(data) != size:
        raise ProtocolError("bad_length", f"{len(data)} bytes, expected {size}")
    if key is not None:
        if tag is None:
            raise ProtocolError("missing_tag")
        if not hmac.compare_digest(tag, sign(key, data[:size])):
            raise ProtocolError("bad_tag")
    payload = data[HEADER_SIZE:size]
    return Message(kind, seq, stamp, _body(kind, count, payload), tag)


def _body(kind: Kind, count: int, payload: bytes) -> Body:
    if kind in _WIDTH:
        values = np.frombuffer(payload, dtype=_F32).reshape(count, _WIDTH[kind])
        if not np.isfinite(values).all():
            raise ProtocolError("not_finite")
        return values
    if kind is Kind.COMMAND:
        (code,) = struct.unpack("<I", payload)
        try:
            return Command(code)
        except ValueError:
            raise ProtocolError("bad_command", str(code)) from None
    if kind is Kind.TELEMETRY:
        return _telemetry(payload)
    if kind is Kind.STATUS_REPLY:
        try:
            status = json.loads(payload.decode("utf-8"))
        except (ValueError, RecursionError):  # RecursionError: "[[[[…" nested too deep
            raise ProtocolError("bad_json") from None
        if not isinstance(status, dict):
            raise ProtocolError("bad_json", "not an object")
        return status
    return None


def _telemetry(payload: bytes) -> Telemetry:
    f = TELEMETRY.unpack(payload)
    return Telemetry(
        tick=f[0],
        state=f[1],
        flags=f[2],
        target_age_ms=f[3],
        valve_bits=f[4],
        measured_kpa=np.array(f[5:15]),
        setpoint_kpa=np.array(f[15:25]),
        target=(f[25], f[26]),
        estimate=(f[27], f[28]),
        lateness_us=f[29],
        overruns=f[30],
        net_drops=f[31],
        reason=f[32].rstrip(b"\0").decode("ascii", "replace"),
    )


def seq_newer(seq: int, last: int) -> bool:
    """RFC 1982 serial-number order: ``seq`` is after ``last`` across the u32 wrap."""
    return 0 < (seq - last) % SEQ_MOD < SEQ_MOD // 2
