"""Rewrite an MCAP file a crash cut short (no DataEnd, no summary) as a finished one.

Stream readers walk a cut file fine, but indexed readers (Foxglove opens files with
``@mcap/core``'s ``McapIndexedReader``) need the Footer, the summary and a Message Index per
channel after each chunk. `repair` walks the source front to back like `read_mcap`, copies
every complete record up to where the data stops (a cut or a damaged chunk), rebuilds each
chunk's message indexes and ends with `McapWriter.close`'s summary. Chunks are copied byte
for byte, so a file our writer produced reads back with the same messages. It also upgrades
a complete file written before the writer wrote message indexes.
"""

from __future__ import annotations

import mmap
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from tailctl.telemetry.mcap import (
    MAGIC,
    OP_ATTACHMENT,
    OP_CHANNEL,
    OP_CHUNK,
    OP_DATA_END,
    OP_HEADER,
    OP_MESSAGE,
    OP_METADATA,
    OP_SCHEMA,
    Cursor,
    McapError,
    McapUnsupported,
    McapWriter,
    chunk_records,
    parse_attachment,
    parse_channel,
    parse_metadata,
    parse_schema,
    records,
)


@dataclass(frozen=True)
class Repaired:
    """What the rewritten file holds; ``stopped`` says where and why the source's data ended
    early ("" = it had its DataEnd: the file was complete)."""

    messages: int
    chunks: int
    stopped: str


def repair(src: str | Path, out: BinaryIO) -> Repaired:
    """Write ``src``'s complete records to ``out`` (a new, empty file) as an indexed MCAP
    file. Raises McapError for a file that is not MCAP or holds what this writer cannot
    index (compressed chunks, messages outside chunks); OSError if it cannot be read."""
    p = Path(src)
    with open(p, "rb") as f:
        if p.stat().st_size < len(MAGIC) or f.read(len(MAGIC)) != MAGIC:
            raise McapError(f"{p}: not an MCAP file")
        # Mapped, not read: a long recording need not fit in memory. The mapping goes with
        # its last view (closing it while an error's traceback holds one would fail).
        data = memoryview(mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ))
    walk = records(data[len(MAGIC) :], str(p), base=len(MAGIC))
    first = next(walk, None)
    if first is None or first[1] != OP_HEADER:
        raise McapError(f"{p}: no Header record after the magic")
    c = Cursor(first[2], str(p))
    profile, library = c.string(), c.string()
    writer = McapWriter(out, [], library, profile, durable=False)
    stopped = "no DataEnd record (the writer did not close the file)"
    try:
        for at, opcode, body in walk:
            if opcode == OP_DATA_END:
                stopped = ""
                break
            _copy(writer, at, opcode, body, str(p))
    except McapUnsupported:
        raise
    except McapError as exc:  # a cut or damaged record: the data ends before it
        stopped = str(exc).removeprefix(f"{p}: ")
    writer.close()
    return Repaired(sum(writer.counts.values()), writer.chunks, stopped)


def _copy(writer: McapWriter, at: int, opcode: int, body: memoryview, where: str) -> None:
    """One top-level record of the data section into ``writer``; the source's own Message
    Index records (if any) are skipped: `McapWriter.chunk` writes them anew."""
    if opcode == OP_SCHEMA:
        writer.schema(*parse_schema(body, where))
    elif opcode == OP_CHANNEL:
        writer.channel(*parse_channel(body, where))
    elif opcode == OP_METADATA:
        writer.metadata(*parse_metadata(body, where))
    elif opcode == OP_ATTACHMENT:
        log_time, create_time, name, media, blob = parse_attachment(body, where)
        writer.attachment(name, media, blob, log_time, create_time)
    elif opcode == OP_CHUNK:
        inner = chunk_records(body, where)
        entries: dict[int, list[tuple[int, int]]] = {}
        for offset, op, rec in records(inner, where):
            if op == OP_MESSAGE:
                channel_id, _seq, log_time = Cursor(rec, where).unpack("<HIQ")
                entries.setdefault(channel_id, []).append((log_time, offset))
            elif op == OP_SCHEMA:
                writer.schema(*parse_schema(rec, where), in_chunk=True)
            elif op == OP_CHANNEL:
                writer.channel(*parse_channel(rec, where), in_chunk=True)
        writer.chunk(bytes(inner), entries)
    elif opcode == OP_MESSAGE:
        raise McapUnsupported(f"{where}: a message outside a chunk at byte {at} (not indexable)")
