"""Salvage of broken MCAP files: every intact chunk, found independently of the framing around it.

Emulator chunks are self-contained (they repeat the schemas and channels), so any chunk whose CRC
holds can be decoded on its own; :func:`salvage` rewrites them as a clean, finished file. The
Metadata records it can still frame -- after the header and between chunks, where a finished or a
killed recording keeps them -- are copied to the output (so the run's settings survive, and a
salvaged recording replays like the original).
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Metadata, Schema

from hil_emulator.errors import McapCorruptError, McapReadError, McapTruncatedError
from hil_emulator.mcap_io import (
    _CHUNK_MIN_LEN,
    _OP_CHANNEL,
    _OP_CHUNK,
    _OP_DATA_END,
    _OP_HEADER,
    _OP_MESSAGE_INDEX,
    _OP_METADATA,
    _OP_SCHEMA,
    _REC_HEAD,
    MAGIC,
    _ChunkContent,
    _parse_chunk,
    _read_body,
)
from hil_emulator.mcap_writer import McapLogWriter
from sim.outputs import partial_path

# ---------------------------------------------------------------------------------------------- salvage


@dataclass
class SalvageReport:
    """What :func:`salvage` recovered: chunk counts/offsets, messages, and unrecovered byte ranges."""

    chunks_recovered: int
    messages_recovered: int
    chunk_offsets: list[int]
    unrecovered_ranges: list[tuple[int, int]]
    messages_dropped_no_channel: int
    original_finished: bool
    metadata_recovered: list[str]

    def as_dict(self) -> dict:
        return {
            "chunks_recovered": self.chunks_recovered,
            "messages_recovered": self.messages_recovered,
            "metadata_recovered": self.metadata_recovered,
            "unrecovered_bytes": sum(b - a for a, b in self.unrecovered_ranges),
            "first_unrecovered_offset": self.unrecovered_ranges[0][0] if self.unrecovered_ranges else None,
            "messages_dropped_no_channel": self.messages_dropped_no_channel,
            "original_finished": self.original_finished,
        }


def find_chunks(data: bytes) -> list[_ChunkContent]:
    """Every chunk record in ``data`` whose structure and CRC hold, found by scanning all bytes.

    Independent of the framing around the chunks, so a corrupted length, index or header elsewhere
    cannot hide an intact chunk.
    """
    found = []
    n = len(data)
    pos = data.find(bytes([_OP_CHUNK]), 0)
    while 0 <= pos <= n - 9:
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        if _CHUNK_MIN_LEN <= length <= n - pos - 9:
            try:
                content = _parse_chunk(data, pos, length)
            except McapReadError:
                content = None
            if content is not None:
                found.append(content)
                pos = data.find(bytes([_OP_CHUNK]), content.end)
                continue
        pos = data.find(bytes([_OP_CHUNK]), pos + 1)
    return found


def salvage(in_path: str | os.PathLike, out_path: str | os.PathLike) -> SalvageReport:
    """Recover every intact chunk of a (possibly truncated or corrupted) MCAP into a clean file.

    Schemas/channels come from the recovered chunks (emulator chunks are self-contained) or from any
    parseable Schema/Channel record before the first chunk. Messages keep their log/publish times and
    payload bytes; they are re-chunked in the output, which is written by :class:`McapLogWriter`.
    Raises McapCorruptError / McapTruncatedError when there is nothing to recover (no output then).
    """
    p = str(in_path)
    try:
        data = Path(p).read_bytes()
    except OSError as exc:
        raise McapReadError(f"cannot read file: {exc.strerror}", path=p) from None
    chunks = find_chunks(data)
    if not chunks:
        if not data.startswith(MAGIC):
            raise McapCorruptError("not an MCAP file and no intact chunk in it", offset=0, path=p)
        raise McapTruncatedError("no complete chunk to recover", offset=len(data), path=p)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    for c in chunks:  # CRC-protected copies first
        for k, v in c.schemas.items():
            schemas.setdefault(k, v)
        for k, v in c.channels.items():
            channels.setdefault(k, v)
    metadata: dict[str, dict[str, str]] = {}
    prelude_end = _scan_prelude(data, schemas, channels, metadata)
    topics: dict[str, tuple[str, dict]] = {}
    for ch in sorted(channels.values(), key=lambda c: c.id):
        sc = schemas.get(ch.schema_id)
        try:
            sdata = json.loads(sc.data) if sc is not None else {}
        except ValueError:
            sdata = {}
        topics.setdefault(ch.topic, (sc.name if sc is not None else "", sdata))
    dropped = 0
    n_msgs = 0
    ranges = []
    cursor = prelude_end  # magic, header, metadata, schemas, channels: read, not lost
    for c in chunks:  # metadata framed after a chunk's message indexes (written between chunks)
        _skip_indexes(data, c.end, metadata)
    # salvaging OUT.tmp (a killed recording of OUT) into OUT: write under another temporary name
    out = Path(out_path)
    other = out.with_name(f"{out.stem}.salvage{out.suffix}.tmp") if _same(partial_path(out), p) else None
    with McapLogWriter(out_path, topics, metadata=metadata, partial=other) as w:
        for c in chunks:
            if c.offset > cursor:
                ranges.append((cursor, c.offset))
            cursor = _skip_indexes(data, c.end)
            for m in c.messages:
                ch = channels.get(m.channel_id)
                if ch is None:
                    dropped += 1
                    continue
                w.write_raw(ch.topic, m.log_time, m.data, m.publish_time)
                n_msgs += 1
    finished = data.endswith(MAGIC) and len(data) >= 2 * len(MAGIC)
    tail_end = len(data)
    if finished:  # the data end / summary / footer after the last chunk are not lost data
        tail_end = cursor
    if tail_end > cursor:
        ranges.append((cursor, tail_end))
    ranges = [(a, b) for a, b in ranges if b - a > 0]
    return SalvageReport(
        len(chunks), n_msgs, [c.offset for c in chunks], ranges, dropped, finished, sorted(metadata)
    )


def _same(a: Path, b: str) -> bool:
    """Whether ``a`` and ``b`` name the same file (or the same path where one does not exist)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return a.absolute() == Path(b).absolute()


def _skip_indexes(data: bytes, pos: int, metadata: dict | None = None) -> int:
    """Offset after the MessageIndex records that follow a chunk (indexes are rebuilt, not lost);
    with ``metadata``, also read the Metadata records framed after them into it (offset not moved)."""
    n = len(data)
    while pos + 9 <= n:
        op, length = _REC_HEAD.unpack_from(data, pos)
        if op != _OP_MESSAGE_INDEX or length > n - pos - 9:
            break
        pos += 9 + length
    if metadata is not None:
        _read_metadata_run(data, pos, metadata)
    return pos


def _read_metadata_run(data: bytes, pos: int, metadata: dict) -> None:
    """Read consecutive, well-framed Metadata records from ``pos`` into ``metadata`` (name -> dict)."""
    n = len(data)
    while pos + 9 <= n:
        op, length = _REC_HEAD.unpack_from(data, pos)
        if op != _OP_METADATA or length > n - pos - 9:
            return
        try:
            md = _read_body(Metadata, data[pos + 9 : pos + 9 + length], pos, "metadata")
        except McapReadError:
            return
        metadata[md.name] = dict(md.metadata)
        pos += 9 + length


def _scan_prelude(data: bytes, schemas: dict, channels: dict, metadata: dict) -> int:
    """Collect Schema/Channel/Metadata records framed from the start of the file up to the first
    problem; returns the offset where that stopped."""
    if not data.startswith(MAGIC):
        return 0
    pos = len(MAGIC)
    n = len(data)
    while pos + 9 <= n:
        op, length = _REC_HEAD.unpack_from(data, pos)
        if length > n - pos - 9 or op in (_OP_CHUNK, _OP_DATA_END):
            return pos
        body = data[pos + 9 : pos + 9 + length]
        try:
            if op == _OP_SCHEMA:
                s = _read_body(Schema, body, pos, "schema")
                schemas.setdefault(s.id, s)
            elif op == _OP_CHANNEL:
                c = _read_body(Channel, body, pos, "channel")
                channels.setdefault(c.id, c)
            elif op == _OP_METADATA:
                md = _read_body(Metadata, body, pos, "metadata")
                metadata[md.name] = dict(md.metadata)
            elif op != _OP_HEADER:
                return pos
        except McapReadError:
            return pos
        pos += 9 + length
    return pos
