"""A small MCAP writer and reader (https://mcap.dev/spec), enough for tailctl's recordings.

Why our own: the recorder is a runtime feature on the Pi's core install, must fsync each
chunk from its own thread, and needs no compression (MCAP offers only lz4/zstd, neither in
the standard library). The format is a magic, then records ``opcode u8 · length u64 ·
body``; strings are ``u32 length · UTF-8``, maps and arrays ``u32 byte length · entries``,
all little-endian; CRC32 is zlib's.

Writer layout, the one the official writers use: Header, Schema and Channel records,
Metadata and Attachments (each made durable at once), then per `McapWriter.write_chunk` one
uncompressed Chunk followed by one Message Index record per channel in it (flushed and
fsynced together: a crash loses at most the chunk being built). `close` adds DataEnd, the
summary (schemas, channels, statistics, chunk / attachment / metadata indexes), one Summary
Offset per group and the Footer: indexed readers (Foxglove's ``McapIndexedReader``, the
``mcap`` package's ``SeekingReader``) need all of it.

`read_mcap` reads sequentially, so it also reads a file a crash cut short: it returns every
complete record and says where the data stopped (``truncated``). `tailctl.telemetry.
mcap_repair` rewrites such a file with its summary.
"""

from __future__ import annotations

import os
import struct
import tempfile
import zlib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
OP_CHUNK, OP_MESSAGE_INDEX, OP_CHUNK_INDEX = 0x06, 0x07, 0x08
OP_ATTACHMENT, OP_ATTACHMENT_INDEX, OP_STATISTICS = 0x09, 0x0A, 0x0B
OP_METADATA, OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = 0x0C, 0x0D, 0x0E, 0x0F

_RECORD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")
_CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed size, uncompressed CRC
_COPY_BLOCK = 1 << 15  # bytes of spilled chunk indexes copied at a time by `close`

#: Per channel id: ``(log time ns, offset of the Message record in the chunk's records)``.
ChunkEntries = Mapping[int, list[tuple[int, int]]]


class McapError(ValueError):
    """A file that is not MCAP or holds a damaged record; the message says where."""


class McapUnsupported(McapError):
    """A valid MCAP feature this module does not handle (compressed chunks)."""


def _str(text: str) -> bytes:
    data = text.encode()
    return struct.pack("<I", len(data)) + data


def _map(entries: Mapping[str, str]) -> bytes:
    body = b"".join(_str(k) + _str(v) for k, v in entries.items())
    return struct.pack("<I", len(body)) + body


def _counts(entries: Mapping[int, int]) -> bytes:
    """A ``Map<uint16, uint64>``."""
    return struct.pack("<I", 10 * len(entries)) + b"".join(
        struct.pack("<HQ", k, v) for k, v in entries.items()
    )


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
    """Appends records to one MCAP file; with ``durable`` each call is fsynced before it
    returns. ``target`` is a new file's path (never overwritten) or an open binary file
    positioned at its start, which `close` finishes but leaves open.

    The chunk indexes wait for the summary in an unnamed file beside the target (gone with
    the process, however it ends), not in memory: a recording grows by a chunk a second for
    as long as the daemon runs, and its writer's memory must not."""

    def __init__(
        self,
        target: str | Path | BinaryIO,
        channels: Iterable[ChannelSpec],
        library: str,
        profile: str = "",
        durable: bool = True,
    ) -> None:
        spill_dir: Path | None = None
        if isinstance(target, str | Path):
            self._f: BinaryIO = open(target, "xb")  # noqa: SIM115 (kept open across chunks)
            self._owned = True
            spill_dir = Path(target).parent
        else:
            self._f, self._owned = target, False
        self._chunk_indexes = tempfile.TemporaryFile(dir=spill_dir)  # noqa: SIM115 (as _f)
        self.chunks = 0
        self.durable = durable
        self.closed = False
        self._crc = 0
        self._offset = 0
        self._schemas: dict[int, bytes] = {}
        self._channels: dict[int, bytes] = {}
        self._indexes: dict[int, list[bytes]] = {
            OP_ATTACHMENT_INDEX: [],
            OP_METADATA_INDEX: [],
        }
        self.counts: dict[int, int] = {}  # messages per channel id
        self._sequence = 0
        self._start: int | None = None
        self._end = 0
        self._write(MAGIC + record(OP_HEADER, _str(profile) + _str(library)))
        for c in channels:
            self.schema(c.id, c.schema_name, c.schema_encoding, c.schema.encode())
            self.channel(c.id, c.id, c.topic, c.encoding)
        self._commit()

    def _write(self, data: bytes) -> int:
        """Write (not yet durable); returns the offset the data starts at."""
        at = self._offset
        self._f.write(data)
        self._crc = zlib.crc32(data, self._crc)
        self._offset += len(data)
        return at

    def _commit(self) -> None:
        if self.durable:
            self._f.flush()
            os.fsync(self._f.fileno())

    def schema(
        self, schema_id: int, name: str, encoding: str, data: bytes, in_chunk: bool = False
    ) -> None:
        """A Schema record, kept for the summary; ``in_chunk``: it sits inside a chunk's
        records (written by `chunk`), so only the summary gets it. Durable with the next
        committed record."""
        body = struct.pack("<H", schema_id) + _str(name) + _str(encoding)
        rec = record(OP_SCHEMA, body + struct.pack("<I", len(data)) + data)
        self._schemas[schema_id] = rec
        if not in_chunk:
            self._write(rec)

    def channel(
        self,
        channel_id: int,
        schema_id: int,
        topic: str,
        encoding: str,
        metadata: Mapping[str, str] | None = None,
        in_chunk: bool = False,
    ) -> None:
        """A Channel record, kept for the summary (``in_chunk`` as for `schema`)."""
        body = struct.pack("<HH", channel_id, schema_id) + _str(topic) + _str(encoding)
        rec = record(OP_CHANNEL, body + _map(metadata or {}))
        self._channels[channel_id] = rec
        self.counts.setdefault(channel_id, 0)
        if not in_chunk:
            self._write(rec)

    def metadata(self, name: str, entries: Mapping[str, str]) -> None:
        rec = record(OP_METADATA, _str(name) + _map(entries))
        at = self._write(rec)
        index = struct.pack("<QQ", at, len(rec)) + _str(name)
        self._indexes[OP_METADATA_INDEX].append(record(OP_METADATA_INDEX, index))
        self._commit()

    def attachment(
        self, name: str, media_type: str, data: bytes, time_ns: int, create_ns: int | None = None
    ) -> None:
        """An Attachment logged at ``time_ns``, created at ``create_ns`` (default: the same)."""
        create = time_ns if create_ns is None else create_ns
        body = struct.pack("<QQ", time_ns, create) + _str(name) + _str(media_type)
        body += struct.pack("<Q", len(data)) + data
        body += struct.pack("<I", zlib.crc32(body))
        rec = record(OP_ATTACHMENT, body)
        at = self._write(rec)
        index = struct.pack("<QQQQQ", at, len(rec), time_ns, create, len(data))
        index += _str(name) + _str(media_type)
        self._indexes[OP_ATTACHMENT_INDEX].append(record(OP_ATTACHMENT_INDEX, index))
        self._commit()

    def write_chunk(self, messages: Iterable[tuple[int, int, bytes]]) -> int:
        """One chunk of ``(channel id, log time ns, JSON bytes)``; returns messages written."""
        parts: list[bytes] = []
        entries: dict[int, list[tuple[int, int]]] = {}
        size = 0
        for channel_id, log_time, data in messages:
            rec = message_record(channel_id, self._sequence, log_time, data)
            entries.setdefault(channel_id, []).append((log_time, size))
            parts.append(rec)
            size += len(rec)
            self._sequence += 1
        if not parts:
            return 0
        self.chunk(b"".join(parts), entries)
        return len(parts)

    def chunk(self, records: bytes, entries: ChunkEntries) -> None:
        """A Chunk of these encoded records and its Message Index records, durable on
        return; ``entries`` locate its messages."""
        times = [t for found in entries.values() for t, _ in found]
        start, end = (min(times), max(times)) if times else (0, 0)
        head = _CHUNK_HEAD.pack(start, end, len(records), zlib.crc32(records))
        chunk = record(OP_CHUNK, head + _str("") + struct.pack("<Q", len(records)) + records)
        at = self._write(chunk)
        offsets, indexes, pos = {}, [], at + len(chunk)
        for channel_id, found in entries.items():
            flat = [v for entry in found for v in entry]
            body = struct.pack(f"<HI{len(flat)}Q", channel_id, 8 * len(flat), *flat)
            offsets[channel_id] = pos
            indexes.append(record(OP_MESSAGE_INDEX, body))
            pos += len(indexes[-1])
            self.counts[channel_id] = self.counts.get(channel_id, 0) + len(found)
        self._write(b"".join(indexes))
        index = struct.pack("<QQQQ", start, end, at, len(chunk)) + _counts(offsets)
        index += struct.pack("<Q", pos - at - len(chunk)) + _str("")
        index += struct.pack("<QQ", len(records), len(records))
        self._chunk_indexes.write(record(OP_CHUNK_INDEX, index))
        self.chunks += 1
        if times:
            self._start = start if self._start is None else min(self._start, start)
            self._end = max(self._end, end)
        self._commit()

    def close(self) -> None:
        """DataEnd, the summary section, its offsets and the Footer: the file is indexed.

        The chunk indexes are copied from their spill file in blocks: a recording of a week
        has 600,000 of them (≈ 90 MB), and even an hour's ≈ 0.5 MB, joined into one string
        and copied twice on the way out, raised the heap's high-water mark by ≈ 1.7 MB at
        every new segment."""
        if self.closed:
            return
        self.closed = True
        self._write(record(OP_DATA_END, struct.pack("<I", self._crc)))
        stats = struct.pack(
            "<QHIIIIQQ",
            sum(self.counts.values()),
            len(self._schemas),
            len(self._channels),
            len(self._indexes[OP_ATTACHMENT_INDEX]),
            len(self._indexes[OP_METADATA_INDEX]),
            self.chunks,
            self._start or 0,
            self._end,
        )
        spill = self._chunk_indexes
        spilled = spill.tell()
        groups: dict[int, list[bytes] | None] = {
            OP_SCHEMA: list(self._schemas.values()),
            OP_CHANNEL: list(self._channels.values()),
            OP_STATISTICS: [record(OP_STATISTICS, stats + _counts(self.counts))],
            OP_CHUNK_INDEX: None if spilled else [],  # None: the spill file's contents
            **self._indexes,
        }
        summary_start = self._offset
        crc = 0  # the Footer's: of the summary, its offsets and the Footer's head
        offsets = []
        for opcode, records in groups.items():
            at = self._offset
            if records is None:
                spill.seek(0)
                while block := spill.read(_COPY_BLOCK):
                    self._write(block)
                    crc = zlib.crc32(block, crc)
            elif records:
                data = b"".join(records)
                self._write(data)
                crc = zlib.crc32(data, crc)
            else:
                continue
            group = struct.pack("<BQQ", opcode, at, self._offset - at)
            offsets.append(record(OP_SUMMARY_OFFSET, group))
        spill.close()
        footer_head = _RECORD.pack(OP_FOOTER, 20) + struct.pack("<QQ", summary_start, self._offset)
        rest = b"".join([*offsets, footer_head])
        crc = zlib.crc32(rest, crc)
        self._write(rest + struct.pack("<I", crc) + MAGIC)
        self._f.flush()
        os.fsync(self._f.fileno())
        if self._owned:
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


class Cursor:
    """Reads the fields of one record's body; `McapError` (naming ``where``) if it ends early."""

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

    def blob(self, prefix: str = "<I") -> bytes:
        (n,) = self.unpack(prefix)
        return bytes(self.take(n))

    def mapping(self) -> dict[str, str]:
        inner = Cursor(self.blob(), self.where)
        out = {}
        while inner.pos < len(inner.data):
            key = inner.string()
            out[key] = inner.string()
        return out


def records(
    data: bytes | memoryview, where: str, base: int = 0
) -> Iterator[tuple[int, int, memoryview]]:
    """(offset, opcode, body) of each complete record (offsets from ``base``); raises
    McapError at a cut-off one."""
    data = memoryview(data)
    pos = 0
    while pos < len(data):
        if pos + _RECORD.size > len(data):
            raise McapError(f"{where}: cut off at byte {base + pos}")
        opcode, length = _RECORD.unpack_from(data, pos)
        start = pos + _RECORD.size
        if start + length > len(data):
            raise McapError(f"{where}: record at byte {base + pos} cut off")
        yield base + pos, opcode, data[start : start + length]
        pos = start + length


def chunk_records(body: memoryview, where: str) -> memoryview:
    """The records of an uncompressed Chunk, checked against its size and CRC."""
    c = Cursor(body, where)
    _start, _end, size, crc = c.unpack(_CHUNK_HEAD.format)
    compression = c.string()
    data = c.take(c.unpack("<Q")[0])
    if compression:
        raise McapUnsupported(f"{where}: {compression!r} chunks are not supported")
    if len(data) != size or (crc and zlib.crc32(data) != crc):
        raise McapError(f"{where}: chunk CRC mismatch (damaged chunk)")
    return data


def parse_schema(body: memoryview, where: str) -> tuple[int, str, str, bytes]:
    """(id, name, encoding, data)."""
    c = Cursor(body, where)
    return c.unpack("<H")[0], c.string(), c.string(), c.blob()


def parse_channel(body: memoryview, where: str) -> tuple[int, int, str, str, dict[str, str]]:
    """(id, schema id, topic, message encoding, metadata)."""
    c = Cursor(body, where)
    cid, sid = c.unpack("<HH")
    return cid, sid, c.string(), c.string(), c.mapping()


def parse_metadata(body: memoryview, where: str) -> tuple[str, dict[str, str]]:
    """(name, entries)."""
    c = Cursor(body, where)
    return c.string(), c.mapping()


def parse_attachment(body: memoryview, where: str) -> tuple[int, int, str, str, bytes]:
    """(log time, create time, name, media type, data)."""
    c = Cursor(body, where)
    log_time, create_time = c.unpack("<QQ")
    name, media = c.string(), c.string()
    return log_time, create_time, name, media, c.blob("<Q")


def _read_into(out: McapContents, data: memoryview, where: str, schemas: dict) -> bool:
    """Parse records into ``out``; True when the data section's end (DataEnd) was reached:
    the summary after it repeats what the data section held."""
    for _at, opcode, body in records(data, where):
        if opcode == OP_SCHEMA:
            sid, name, encoding, text = parse_schema(body, where)
            schemas[sid] = (name, encoding, text.decode())
        elif opcode == OP_CHANNEL:
            cid, sid, topic, encoding, _meta = parse_channel(body, where)
            name, schema_encoding, schema = schemas.get(sid, ("", "", ""))
            out.channels[cid] = ChannelSpec(cid, topic, name, schema, encoding, schema_encoding)
        elif opcode == OP_MESSAGE:
            cid, _seq, log_time, _pub = _MESSAGE.unpack_from(body)
            out.messages.append((cid, log_time, bytes(body[_MESSAGE.size :])))
        elif opcode == OP_CHUNK:
            _read_into(out, chunk_records(body, where), where, schemas)
        elif opcode == OP_METADATA:
            name, entries = parse_metadata(body, where)
            out.metadata[name] = entries
        elif opcode == OP_ATTACHMENT:
            _log, _create, name, _media, blob = parse_attachment(body, where)
            out.attachments[name] = blob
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
