"""A small MCAP writer and reader (https://mcap.dev/spec), enough for tailctl's recordings.

Why our own: the recorder is a runtime feature on the Pi's core install, must fsync each
chunk from its own thread, and needs no compression (MCAP offers only lz4/zstd, neither in
the standard library). The format is a magic, then records ``opcode u8 · length u64 ·
body``; strings are ``u32 length · UTF-8``, maps ``u32 byte length · entries``, all
little-endian; CRC32 is zlib's.

Writer layout: Header, Schema and Channel records, Metadata and Attachments (each fsynced
at once), then one uncompressed Chunk per `McapWriter.write_chunk` call (flushed and
fsynced: a crash loses at most the chunk being built). `close` adds DataEnd, a summary
(schemas, channels, statistics, chunk / metadata / attachment indexes) and the Footer.

`read_mcap` reads sequentially, so it also reads a file a crash cut short: it returns every
complete record and says where the data stopped (``truncated``).
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
OP_CHUNK = 0x06
OP_CHUNK_INDEX, OP_ATTACHMENT, OP_ATTACHMENT_INDEX = 0x08, 0x09, 0x0A
OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX, OP_DATA_END = 0x0B, 0x0C, 0x0D, 0x0F

_RECORD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")


class McapError(ValueError):
    """A file that is not MCAP or holds a damaged record; the message says where."""


def _str(text: str) -> bytes:
    data = text.encode()
    return struct.pack("<I", len(data)) + data


def _map(entries: Mapping[str, str]) -> bytes:
    body = b"".join(_str(k) + _str(v) for k, v in entries.items())
    return struct.pack("<I", len(body)) + body


def record(opcode: int, body: bytes) -> bytes:
    return _RECORD.pack(opcode, len(body)) + body


def message_record(channel_id: int, sequence: int, log_time_ns: int, data: bytes) -> bytes:
    body = _MESSAGE.pack(channel_id, sequence, log_time_ns, log_time_ns) + data
    return _RECORD.pack(OP_MESSAGE, len(body)) + body


@dataclass(frozen=True)
class ChannelSpec:
    """One topic: its id, JSON schema (name + text) and message encoding."""

    id: int
    topic: str
    schema_name: str
    schema: str
    encoding: str = "json"
    schema_encoding: str = "jsonschema"


class McapWriter:
    """Appends chunks of messages to one MCAP file, each made durable before it returns."""

    def __init__(self, path: str | Path, channels: Iterable[ChannelSpec], library: str) -> None:
        self.path = Path(path)
        self.channels = list(channels)
        self._f: BinaryIO = open(self.path, "xb")  # noqa: SIM115 (kept open across chunks)
        self._crc = 0
        self._offset = 0
        self._summary: list[bytes] = []
        self._chunk_indexes: list[bytes] = []
        self._counts = {c.id: 0 for c in self.channels}
        self._sequence = 0
        self._start: int | None = None
        self._end = 0
        self._metadata = 0
        self._attachments = 0
        head = [MAGIC, record(OP_HEADER, _str("") + _str(library))]
        for c in self.channels:
            schema = struct.pack("<H", c.id) + _str(c.schema_name) + _str(c.schema_encoding)
            schema += _str(c.schema)  # bytes field: u32 length prefix, like a string
            channel = struct.pack("<HH", c.id, c.id) + _str(c.topic) + _str(c.encoding) + _map({})
            for rec in (record(OP_SCHEMA, schema), record(OP_CHANNEL, channel)):
                head.append(rec)
                self._summary.append(rec)
        self._append(b"".join(head))

    def _append(self, data: bytes) -> int:
        """Write, flush and fsync; returns the offset the data starts at."""
        at = self._offset
        self._f.write(data)
        self._f.flush()
        os.fsync(self._f.fileno())
        self._crc = zlib.crc32(data, self._crc)
        self._offset += len(data)
        return at

    def metadata(self, name: str, entries: Mapping[str, str]) -> None:
        rec = record(OP_METADATA, _str(name) + _map(entries))
        at = self._append(rec)
        index = struct.pack("<QQ", at, len(rec)) + _str(name)
        self._summary.append(record(OP_METADATA_INDEX, index))
        self._metadata += 1

    def attachment(self, name: str, media_type: str, data: bytes, time_ns: int) -> None:
        body = struct.pack("<QQ", time_ns, time_ns) + _str(name) + _str(media_type)
        body += struct.pack("<Q", len(data)) + data
        body += struct.pack("<I", zlib.crc32(body))
        rec = record(OP_ATTACHMENT, body)
        at = self._append(rec)
        index = struct.pack("<QQQQQ", at, len(rec), time_ns, time_ns, len(data))
        self._summary.append(record(OP_ATTACHMENT_INDEX, index + _str(name) + _str(media_type)))
        self._attachments += 1

    def write_chunk(self, messages: Iterable[tuple[int, int, bytes]]) -> int:
        """One chunk of ``(channel id, log time ns, JSON bytes)``; returns messages written."""
        parts: list[bytes] = []
        start, end = None, 0
        for channel_id, log_time, data in messages:
            parts.append(message_record(channel_id, self._sequence, log_time, data))
            self._sequence += 1
            self._counts[channel_id] += 1
            start = log_time if start is None else min(start, log_time)
            end = max(end, log_time)
        if start is None:
            return 0
        records = b"".join(parts)
        body = struct.pack("<QQQI", start, end, len(records), zlib.crc32(records)) + _str("")
        body += struct.pack("<Q", len(records)) + records
        rec = record(OP_CHUNK, body)
        at = self._append(rec)
        index = struct.pack("<QQQQ", start, end, at, len(rec)) + _map({})
        index += struct.pack("<Q", 0) + _str("") + struct.pack("<QQ", len(records), len(records))
        self._chunk_indexes.append(record(OP_CHUNK_INDEX, index))
        self._start = start if self._start is None else min(self._start, start)
        self._end = max(self._end, end)
        return len(parts)

    def close(self) -> None:
        """DataEnd, the summary section and the Footer: the file becomes indexed."""
        if self._f.closed:
            return
        data_end = record(OP_DATA_END, struct.pack("<I", self._crc))
        summary_start = self._offset + len(data_end)
        counts = b"".join(struct.pack("<HQ", k, v) for k, v in self._counts.items())
        stats = struct.pack(
            "<QHIIIIQQ",
            sum(self._counts.values()),
            len(self.channels),
            len(self.channels),
            self._attachments,
            self._metadata,
            len(self._chunk_indexes),
            self._start or 0,
            self._end,
        )
        stats += struct.pack("<I", len(counts)) + counts
        summary = b"".join([*self._summary, record(OP_STATISTICS, stats), *self._chunk_indexes])
        footer_head = _RECORD.pack(OP_FOOTER, 20) + struct.pack("<QQ", summary_start, 0)
        crc = zlib.crc32(summary + footer_head)
        self._append(data_end + summary + footer_head + struct.pack("<I", crc) + MAGIC)
        self._f.close()


# ------------------------------------------------------------------------------ reading


@dataclass
class McapContents:
    """Everything `read_mcap` found, in file order."""

    channels: dict[int, ChannelSpec] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    messages: list[tuple[int, int, bytes]] = field(default_factory=list)  # (channel, ns, data)
    truncated: str = ""  # why reading stopped early ("" = the file ended with its footer)

    def by_topic(self) -> dict[str, list[tuple[int, bytes]]]:
        out: dict[str, list[tuple[int, bytes]]] = {c.topic: [] for c in self.channels.values()}
        for channel_id, log_time, data in self.messages:
            out[self.channels[channel_id].topic].append((log_time, data))
        return out


class _Cursor:
    def __init__(self, data: bytes | memoryview, where: str) -> None:
        self.data, self.pos, self.where = memoryview(data), 0, where

    def take(self, n: int) -> memoryview:
        if self.pos + n > len(self.data):
            raise McapError(f"{self.where}: record ends early")
        out = self.data[self.pos : self.pos + n]
        self.pos += n
        return out

    def unpack(self, fmt: str) -> tuple[int, ...]:
        s = struct.Struct(fmt)
        return s.unpack(self.take(s.size))

    def string(self) -> str:
        (n,) = self.unpack("<I")
        return bytes(self.take(n)).decode()

    def mapping(self) -> dict[str, str]:
        (n,) = self.unpack("<I")
        inner = _Cursor(self.take(n), self.where)
        out = {}
        while inner.pos < n:
            key = inner.string()
            out[key] = inner.string()
        return out


def _records(data: memoryview, where: str) -> Iterable[tuple[int, memoryview]]:
    """(opcode, body) of each complete record; raises McapError at a cut-off one."""
    pos = 0
    while pos < len(data):
        if pos + _RECORD.size > len(data):
            raise McapError(f"{where}: cut off at byte {pos}")
        opcode, length = _RECORD.unpack_from(data, pos)
        start = pos + _RECORD.size
        if start + length > len(data):
            raise McapError(f"{where}: record at byte {pos} cut off")
        yield opcode, data[start : start + length]
        pos = start + length


def _read_into(out: McapContents, data: memoryview, where: str, schemas: dict) -> bool:
    """Parse records into ``out``; True when the data section's end (DataEnd) was reached:
    the summary after it repeats what the data section held."""
    for opcode, body in _records(data, where):
        c = _Cursor(body, where)
        if opcode == OP_SCHEMA:
            (sid,) = c.unpack("<H")
            name, encoding = c.string(), c.string()
            schemas[sid] = (name, encoding, c.string())
        elif opcode == OP_CHANNEL:
            cid, sid = c.unpack("<HH")
            topic, encoding = c.string(), c.string()
            name, schema_encoding, schema = schemas.get(sid, ("", "", ""))
            out.channels[cid] = ChannelSpec(cid, topic, name, schema, encoding, schema_encoding)
        elif opcode == OP_MESSAGE:
            cid, _seq, log_time, _pub = c.unpack("<HIQQ")
            out.messages.append((cid, log_time, bytes(body[_MESSAGE.size :])))
        elif opcode == OP_CHUNK:
            _start, _end, size, crc = c.unpack("<QQQI")
            compression = c.string()
            (n,) = c.unpack("<Q")
            records = c.take(n)
            if compression:
                raise McapError(f"{where}: {compression!r} chunks are not supported")
            if len(records) != size or (crc and zlib.crc32(records) != crc):
                raise McapError(f"{where}: chunk CRC mismatch (damaged chunk)")
            _read_into(out, records, where, schemas)
        elif opcode == OP_METADATA:
            name = c.string()
            out.metadata[name] = c.mapping()
        elif opcode == OP_ATTACHMENT:
            c.unpack("<QQ")
            name, _media = c.string(), c.string()
            (n,) = c.unpack("<Q")
            out.attachments[name] = bytes(c.take(n))
        elif opcode == OP_DATA_END:
            return True
    return False


def read_mcap(path: str | Path) -> McapContents:
    """Read an MCAP file front to back; a file cut short yields what was complete."""
    p = Path(path)
    data = memoryview(p.read_bytes())
    if bytes(data[: len(MAGIC)]) != MAGIC:
        raise McapError(f"{p}: not an MCAP file")
    out = McapContents()
    try:
        complete = _read_into(out, data[len(MAGIC) :], str(p), {})
    except McapError as exc:
        out.truncated = str(exc)
    else:
        if not complete:
            out.truncated = f"{p}: no DataEnd record (the writer did not close the file)"
    return out
