"""The MCAP writer of the emulator (format and crash safety: :mod:`hil_emulator.mcap_io`).

:class:`McapLogWriter` writes JSON messages chunk by chunk under ``<path>.tmp`` and renames the
finished file to ``path``; :func:`json_floats` builds the JSON text of a float array for the hot loop.
Both are importable from :mod:`hil_emulator.mcap_io` too.
"""

from __future__ import annotations

import json
import math
import os
import struct
import zlib

from mcap.data_stream import RecordBuilder
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from hil_emulator.mcap_io import (
    _MSG_HEAD,
    _OP_CHANNEL,
    _OP_CHUNK_INDEX,
    _OP_FOOTER,
    _OP_MESSAGE,
    _OP_MESSAGE_INDEX,
    _OP_METADATA_INDEX,
    _OP_SCHEMA,
    _OP_STATISTICS,
    LIBRARY,
    MAGIC,
    PROFILE,
    TICK_NS,
    TOPIC_SCHEMAS,
)
from sim.errors import NonFiniteError, OutputError
from sim.outputs import PartialFile, reason

# ---------------------------------------------------------------------------------------------- writer


class McapLogWriter:
    """Writes JSON messages to an MCAP file chunk by chunk, flushing each chunk to the OS.

    Parameters: ``path``; ``topics`` (topic -> (schema name, JSON schema), all registered up front);
    ``chunk_ns``: a chunk is closed and flushed when a message arrives whose log time is
    ``>= chunk_start + chunk_ns`` (default 100 ms); ``fsync``: also ``os.fsync`` after each chunk
    (power-loss safety; off by default -- a killed process keeps everything flushed to the OS);
    ``metadata``: name -> {str: str} records written right after the header; ``partial``: another
    temporary name than ``<path>.tmp``.

    The file is written as ``partial_path`` (``<path>.tmp``) and renamed to ``path`` by
    :meth:`close`; leaving a ``with`` block by an exception finishes it but keeps it under
    ``partial_path`` (``path`` is untouched). A write that fails raises OutputError naming both.
    Raises RunLockedError if another process is writing ``path``.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        topics: dict[str, tuple[str, dict]] | None = None,
        *,
        chunk_ns: int = 50 * TICK_NS,
        fsync: bool = False,
        metadata: dict[str, dict[str, str]] | None = None,
        partial: str | os.PathLike | None = None,
    ):
        self.path = str(path)
        self._out = PartialFile(path, partial)
        self.partial_path = str(self._out.tmp)
        self._f = self._out.file
        self._metadata_indexes: list[MetadataIndex] = []
        self._chunk_ns = int(chunk_ns)
        self._fsync = fsync
        self._crc = 0
        self._pos = 0
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._topic_ids: dict[str, int] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._counts: dict[int, int] = {}
        self._seq: dict[int, int] = {}
        self._start_time: int | None = None
        self._end_time = 0
        self._closed = False
        self._reset_chunk()
        self._emit(MAGIC)
        rb = RecordBuilder()
        Header(profile=PROFILE, library=LIBRARY).write(rb)
        self._emit(rb.end())
        for name, data in (metadata or {}).items():
            self._write_metadata(name, data)
        rb = RecordBuilder()
        for topic, (schema_name, schema) in (TOPIC_SCHEMAS if topics is None else topics).items():
            sid = len(self._schemas) + 1
            self._schemas.append(
                Schema(id=sid, name=schema_name, encoding="jsonschema", data=json.dumps(schema).encode())
            )
            self._channels.append(
                Channel(id=sid, topic=topic, message_encoding="json", schema_id=sid, metadata={})
            )
            self._topic_ids[topic] = sid
            self._seq[sid] = 0
        for rec in (*self._schemas, *self._channels):
            rec.write(rb)
        self._emit(rb.end())
        self._prelude = self._prelude_bytes()
        self._flush_os()

    def _prelude_bytes(self) -> bytes:
        rb = RecordBuilder()
        for rec in (*self._schemas, *self._channels):
            rec.write(rb)
        return rb.end()

    def _emit(self, data: bytes) -> None:
        try:
            self._f.write(data)
        except OSError as exc:
            raise self._failed(exc) from None
        self._crc = zlib.crc32(data, self._crc)
        self._pos += len(data)

    def _failed(self, exc: OSError) -> OutputError:
        """The error of a failed write; the partial file is closed and kept."""
        self._out.keep()
        self._closed = True
        return OutputError(
            f"cannot write {self.path}: {reason(exc)} (the partial recording is kept in {self.partial_path})"
        )

    def _write_metadata(self, name: str, data: dict) -> None:
        rb = RecordBuilder()
        Metadata(name=str(name), metadata={str(k): str(v) for k, v in data.items()}).write(rb)
        record = rb.end()
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(record), name=str(name)))
        self._emit(record)

    def add_metadata(self, name: str, data: dict) -> None:
        """Write a Metadata record now (after closing the chunk in progress), e.g. a run's result."""
        self.flush()
        self._write_metadata(name, data)
        self._flush_os()

    def _flush_os(self) -> None:
        try:
            self._f.flush()
            if self._fsync:
                os.fsync(self._f.fileno())
        except OSError as exc:
            raise self._failed(exc) from None

    def _reset_chunk(self) -> None:
        self._buf: list[bytes] = []
        self._buf_len = 0
        self._chunk_start: int | None = None
        self._chunk_end = 0
        self._chunk_index: dict[int, list[tuple[int, int]]] = {}

    @property
    def topics(self) -> list[str]:
        return list(self._topic_ids)

    def write(self, topic: str, log_time: int, payload: dict, publish_time: int | None = None) -> None:
        """Append one message. ``payload`` must be JSON-serialisable and finite (else NonFiniteError)."""
        try:
            data = json.dumps(payload, allow_nan=False, separators=(",", ":")).encode()
        except ValueError as exc:
            raise NonFiniteError(f"non-finite value in message on {topic} at log_time {log_time}") from exc
        self.write_raw(topic, log_time, data, publish_time)

    def write_json(self, topic: str, log_time: int, text: str) -> None:
        """Append a message whose JSON text the caller built (hot loop; see :func:`json_floats`)."""
        self.write_raw(topic, log_time, text.encode())

    def write_raw(self, topic: str, log_time: int, data: bytes, publish_time: int | None = None) -> None:
        """Append one already-encoded message."""
        cid = self._topic_ids[topic]
        log_time = int(log_time)
        if self._chunk_start is not None and log_time - self._chunk_start >= self._chunk_ns:
            self.flush()
        if self._chunk_start is None:
            self._chunk_start = log_time
            self._buf.append(self._prelude)
            self._buf_len = len(self._prelude)
        seq = self._seq[cid]
        self._seq[cid] = seq + 1
        pt = log_time if publish_time is None else int(publish_time)
        self._chunk_index.setdefault(cid, []).append((log_time, self._buf_len))
        rec = _MSG_HEAD.pack(_OP_MESSAGE, 22 + len(data), cid, seq, log_time, pt) + data
        self._buf.append(rec)
        self._buf_len += len(rec)
        self._chunk_start = min(self._chunk_start, log_time)
        self._chunk_end = max(self._chunk_end, log_time)
        self._counts[cid] = self._counts.get(cid, 0) + 1
        self._start_time = log_time if self._start_time is None else min(self._start_time, log_time)
        self._end_time = max(self._end_time, log_time)

    def flush(self) -> None:
        """Close the chunk in progress (if any), write it and its message indexes, flush to the OS."""
        if not self._chunk_index:
            return
        raw = b"".join(self._buf)
        chunk = Chunk(
            compression="",
            data=raw,
            message_start_time=self._chunk_start,
            message_end_time=self._chunk_end,
            uncompressed_crc=zlib.crc32(raw),
            uncompressed_size=len(raw),
        )
        rb = RecordBuilder()
        chunk.write(rb)
        chunk_bytes = rb.end()
        chunk_offset = self._pos
        self._emit(chunk_bytes)
        index_offsets = {}
        parts = []
        at = self._pos
        for cid, entries in self._chunk_index.items():  # MessageIndex records, packed in one go
            index_offsets[cid] = at
            flat = [x for e in entries for x in e]
            rec = struct.pack(
                f"<BQHI{len(flat)}Q", _OP_MESSAGE_INDEX, 6 + 8 * len(flat), cid, 8 * len(flat), *flat
            )
            parts.append(rec)
            at += len(rec)
        idx_bytes = b"".join(parts)
        self._emit(idx_bytes)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=chunk.message_start_time,
                message_end_time=chunk.message_end_time,
                chunk_start_offset=chunk_offset,
                chunk_length=len(chunk_bytes),
                message_index_offsets=index_offsets,
                message_index_length=len(idx_bytes),
                compression="",
                compressed_size=len(raw),
                uncompressed_size=len(raw),
            )
        )
        self._flush_os()
        self._reset_chunk()

    def close(self, commit: bool = True) -> None:
        """Write the last chunk, DataEnd (data-section CRC), the summary and the footer, then rename
        the file to ``path`` (``commit=False``: keep it finished under ``partial_path``)."""
        if self._closed:
            return
        self.flush()
        rb = RecordBuilder()
        DataEnd(data_section_crc=self._crc).write(rb)
        self._emit(rb.end())
        summary_start = self._pos
        sb = RecordBuilder()
        offsets = []
        groups = (
            (_OP_SCHEMA, self._schemas),
            (_OP_CHANNEL, self._channels),
            (
                _OP_STATISTICS,
                [
                    Statistics(
                        attachment_count=0,
                        channel_count=len(self._channels),
                        channel_message_counts=dict(self._counts),
                        chunk_count=len(self._chunk_indexes),
                        message_count=sum(self._counts.values()),
                        message_end_time=self._end_time,
                        message_start_time=self._start_time or 0,
                        metadata_count=len(self._metadata_indexes),
                        schema_count=len(self._schemas),
                    )
                ],
            ),
            (_OP_CHUNK_INDEX, self._chunk_indexes),
            (_OP_METADATA_INDEX, self._metadata_indexes),
        )
        for opcode, records in groups:
            start = sb.count
            for rec in records:
                rec.write(sb)
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode, group_start=summary_start + start, group_length=sb.count - start
                )
            )
        summary_offset_start = summary_start + sb.count
        for off in offsets:
            off.write(sb)
        summary = sb.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", _OP_FOOTER, 20, summary_start, summary_offset_start), crc)
        rb = RecordBuilder()
        Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc).write(
            rb
        )
        try:
            self._f.write(summary + rb.end() + MAGIC)
        except OSError as exc:
            raise self._failed(exc) from None
        self._closed = True
        if commit:
            self._out.commit()
        else:
            self._out.keep()

    def abort(self) -> None:
        """Close the OS file without finishing it: the partial file stays at ``partial_path``, as a
        killed recorder leaves it (used in tests)."""
        self._out.keep()
        self._closed = True

    def __enter__(self) -> McapLogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
            return
        try:  # finished, but kept under the temporary name: the target stays as it was
            self.close(commit=False)
        except Exception:  # the body's exception propagates; a failing close must not mask it
            self.abort()


def json_floats(values) -> str:
    """JSON array text of finite floats, exactly as ``json.dumps`` writes them (``float.__repr__``).

    Raises NonFiniteError on NaN/inf. ``values``: a sequence of Python floats (use ``.tolist()``).
    """
    for v in values:
        if not math.isfinite(v):
            raise NonFiniteError(f"non-finite value {v!r} in a message")
    return "[" + ",".join(map(repr, values)) + "]"
