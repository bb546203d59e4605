"""MCAP recording for the emulator: a crash-safe writer, a strict reader and ``salvage``.

Format (standard MCAP, opens in Foxglove): JSON messages (``message_encoding="json"``) with JSON-Schema
schemas (``encoding="jsonschema"``); one channel per topic (:data:`TOPIC_SCHEMAS`); ``log_time`` in
integer nanoseconds, ``tick * TICK_NS`` for emulator recordings.

Crash safety: the file is written under ``<path>.tmp`` (locked against a second writer) and renamed to
``path`` only when it is finished (:class:`sim.outputs.PartialFile`), so ``path`` never holds a partial
file and keeps its old contents until the new recording is complete. Every chunk is *self-contained*
-- it repeats the Schema and Channel records of the file before its messages -- and is written and
flushed to the OS as soon as it spans ``chunk_ns`` of log time (100 ms by default), so a killed
process loses at most the chunk in progress, its ``<path>.tmp`` stays salvageable, and any single
complete chunk can be decoded on its own. Chunks carry CRC-32s of their contents; a finished file also
carries the data-section CRC (DataEnd) and the summary CRC (Footer), so any flipped byte in a finished
file is detected.

Metadata records (name -> {str: str}, e.g. the run's settings) follow the header, or come later
(:meth:`McapLogWriter.add_metadata`, e.g. the run's result); a finished file indexes them with
MetadataIndex records in its summary, so the official reader's ``iter_metadata()`` and Foxglove see
them.

Reading (:func:`read_mcap`) walks the records from the start, validates every CRC and field, and
raises a specific :class:`~hil_emulator.errors.McapReadError` subclass naming the byte offset (and the
topic where known); ``mcap_salvage.salvage`` scans the bytes for every chunk whose CRC holds, independent of
the framing around it, and rewrites them as a clean file (:mod:`hil_emulator.mcap_salvage`).
"""

from __future__ import annotations

import io
import json
import math
import os
import struct
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.records import (
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
)

from hil_emulator.errors import (
    McapCorruptError,
    McapCRCError,
    McapNonFiniteError,
    McapReadError,
    McapSchemaError,
    McapTimeOrderError,
    McapTruncatedError,
)

MAGIC = b"\x89MCAP0\r\n"
TICK_NS = 2_000_000  # one 500 Hz control tick, ns
PROFILE = ""
LIBRARY = "delan-harness hil_emulator"

# MCAP opcodes
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_MESSAGE_INDEX, _OP_CHUNK_INDEX, _OP_ATTACHMENT, _OP_ATTACHMENT_INDEX = 0x07, 0x08, 0x09, 0x0A
_OP_STATISTICS, _OP_METADATA, _OP_METADATA_INDEX, _OP_SUMMARY_OFFSET, _OP_DATA_END = (
    0x0B,
    0x0C,
    0x0D,
    0x0E,
    0x0F,
)
_MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log_time, publish_time
_REC_HEAD = struct.Struct("<BQ")
_CHUNK_MIN_LEN = 8 + 8 + 8 + 4 + 4 + 8  # chunk record body without compression name and data


def _num_array(desc: str) -> dict:
    return {"type": "array", "items": {"type": "number"}, "description": desc}


def _obj(title: str, props: dict[str, dict], required: Iterable[str] | None = None) -> dict:
    return {
        "title": title,
        "type": "object",
        "properties": props,
        "required": list(props if required is None else required),
    }


_TICK = {"type": "integer", "description": "control tick (2 ms each)"}
#: topic -> (schema name, JSON schema). Emulator recordings use exactly these.
TOPIC_SCHEMAS: dict[str, tuple[str, dict]] = {
    "/sensors": (
        "delan.hil.Sensors",
        _obj(
            "Sensors",
            {
                "tick": _TICK,
                "stamp_ns": {"type": "integer", "description": "sample time stamp incl. jitter, ns"},
                "counts": {"type": "array", "items": {"type": "integer"}, "description": "encoder counts"},
                "q": _num_array("measured positions, counts x resolution (rad or m)"),
            },
        ),
    ),
    "/command": (
        "delan.hil.Command",
        _obj(
            "Command",
            {
                "tick": _TICK,
                "u": _num_array("command to the amplifier per joint (V for Quanser, N m / N for WAM)"),
                "tau_des": _num_array("controller's desired generalised force per joint (N m or N)"),
            },
        ),
    ),
    "/truth": (
        "delan.hil.Truth",
        _obj(
            "Truth",
            {
                "tick": _TICK,
                "q": _num_array("plant positions (rad or m)"),
                "qd": _num_array("plant velocities (rad/s or m/s)"),
                "tau": _num_array("actuator force applied to the plant this tick (N m or N)"),
            },
        ),
    ),
    "/controller/timing": (
        "delan.hil.ControllerTiming",
        _obj(
            "ControllerTiming",
            {
                "tick": _TICK,
                "duration_ns": {
                    "type": "integer",
                    "description": "the call's time on the run's clock (modelled or measured), ns",
                },
                "deadline_miss": {"type": "boolean", "description": "duration > deadline"},
                "modelled_ns": {
                    "type": "integer",
                    "description": "modelled compute time (virtual clock), ns",
                },
                "measured_ns": {"type": "integer", "description": "measured wall time of the call, ns"},
            },
            ("tick", "duration_ns", "deadline_miss"),  # older recordings have no modelled/measured
        ),
    ),
    "/controller/uncertainty": (
        "delan.hil.ControllerUncertainty",
        _obj(
            "ControllerUncertainty",
            {
                "tick": _TICK,
                "uncertainty": {
                    "type": "number",
                    "description": "the model ensemble's spread at the call's state (max over joints of "
                    "the seeds' tau std / tau scale)",
                },
                "fallback": {"type": "boolean", "description": "the supervisor's fallback is engaged"},
            },
        ),
    ),
    "/events": (
        "delan.hil.Event",
        _obj(
            "Event",
            {
                "tick": _TICK,
                "kind": {"type": "string", "description": "e.g. safety_stop, deadline_miss, upright"},
                "detail": {"type": "string", "description": "human-readable reason"},
            },
        ),
    ),
}


_LENIENT_REQUIRED = {"/sensors": ["stamp_ns", "q"], "/command": ["u"], "/truth": ["q", "qd", "tau"]}
#: For logs from other recorders (a real robot): any schema name, only the fields the emulator reads
#: are required (with the types of :data:`TOPIC_SCHEMAS`).
LENIENT_SCHEMAS: dict[str, tuple[str, dict]] = {
    topic: ("", {**schema, "required": _LENIENT_REQUIRED.get(topic, [])})
    for topic, (_, schema) in TOPIC_SCHEMAS.items()
}


@dataclass
class McapMessage:
    """One decoded message. ``payload`` is the JSON object; ``offset`` the file offset of its chunk."""

    topic: str
    log_time: int
    publish_time: int
    sequence: int
    payload: dict
    offset: int = 0


@dataclass
class McapLog:
    """The messages of a file, per topic in file order, plus the file's metadata records."""

    messages: dict[str, list[McapMessage]]
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    n_chunks: int = 0
    finished: bool = True

    def topic(self, name: str) -> list[McapMessage]:
        return self.messages.get(name, [])


def __getattr__(name: str):
    """``McapLogWriter`` and ``json_floats`` live in :mod:`hil_emulator.mcap_writer` (imported lazily:
    the writer imports this module's schemas and constants)."""
    if name in ("McapLogWriter", "json_floats"):
        from hil_emulator import mcap_writer

        return getattr(mcap_writer, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ---------------------------------------------------------------------------------------------- parsing


@dataclass
class _ChunkContent:
    offset: int
    end: int
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    messages: list[Message]


def _read_body(cls: Any, body: bytes, offset: int, what: str, length: int | None = None) -> Any:
    """Parse one record body with the mcap record class; the body must be consumed exactly."""
    stream = ReadDataStream(io.BytesIO(body))
    try:
        rec = cls.read(stream, length) if length is not None else cls.read(stream)
    except Exception as exc:  # mcap raises EndOfFile/struct.error/UnicodeDecodeError on bad bytes
        raise McapCorruptError(f"unparseable {what} record ({type(exc).__name__})", offset=offset) from None
    if stream.count != len(body):
        raise McapCorruptError(f"{what} record has {len(body) - stream.count} trailing bytes", offset=offset)
    return rec


def _decompress(chunk: Chunk, offset: int) -> bytes:
    if chunk.compression == "":
        return chunk.data
    try:
        if chunk.compression == "zstd":
            import zstandard

            return zstandard.ZstdDecompressor().decompress(
                chunk.data, max_output_size=chunk.uncompressed_size
            )
        if chunk.compression == "lz4":
            import lz4.frame

            return lz4.frame.decompress(chunk.data)
    except ImportError:
        raise McapCorruptError(
            f"no decoder for chunk compression {chunk.compression!r}", offset=offset
        ) from None
    except Exception as exc:
        raise McapCorruptError(f"chunk does not decompress ({type(exc).__name__})", offset=offset) from None
    raise McapCorruptError(f"unknown chunk compression {chunk.compression[:20]!r}", offset=offset)


def _parse_chunk(data: bytes | memoryview, offset: int, length: int) -> _ChunkContent:
    """Decode and validate the chunk record whose body is ``data[offset+9 : offset+9+length]``."""
    body = bytes(data[offset + 9 : offset + 9 + length])
    chunk = _read_body(Chunk, body, offset, "chunk")
    raw = _decompress(chunk, offset)
    if len(raw) != chunk.uncompressed_size:
        raise McapCorruptError("chunk size does not match its header", offset=offset)
    if chunk.uncompressed_crc != 0 and zlib.crc32(raw) != chunk.uncompressed_crc:
        raise McapCRCError("chunk CRC mismatch", offset=offset)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    pos = 0
    while pos < len(raw):
        if pos + 9 > len(raw):
            raise McapCorruptError("chunk ends inside a record header", offset=offset)
        op, rlen = _REC_HEAD.unpack_from(raw, pos)
        if pos + 9 + rlen > len(raw):
            raise McapCorruptError("record overruns its chunk", offset=offset)
        rbody = raw[pos + 9 : pos + 9 + rlen]
        if op == _OP_MESSAGE:
            if rlen < 22:
                raise McapCorruptError("message record too short", offset=offset)
            messages.append(_read_body(Message, rbody, offset, "message", rlen))
        elif op == _OP_SCHEMA:
            s = _read_body(Schema, rbody, offset, "schema")
            schemas[s.id] = s
        elif op == _OP_CHANNEL:
            c = _read_body(Channel, rbody, offset, "channel")
            channels[c.id] = c
        else:
            raise McapCorruptError(f"opcode 0x{op:02x} not allowed inside a chunk", offset=offset)
        pos += 9 + rlen
    if messages:
        t0 = min(m.log_time for m in messages)
        t1 = max(m.log_time for m in messages)
        if (t0, t1) != (chunk.message_start_time, chunk.message_end_time):
            raise McapCorruptError("chunk time range does not match its messages", offset=offset)
    return _ChunkContent(offset, offset + 9 + length, schemas, channels, messages)


def _check_payload(value: Any, schema: dict, path: str) -> str | None:
    """Minimal JSON-Schema check (object/array/number/integer/boolean/string); returns a problem."""
    t = schema.get("type")
    if t == "object":
        if not isinstance(value, dict):
            return f"{path or 'message'} is not an object"
        for key in schema.get("required", []):
            if key not in value:
                return f"missing field {path + key!r}"
        for key, sub in schema.get("properties", {}).items():
            if key in value:
                problem = _check_payload(value[key], sub, f"{path}{key}.")
                if problem:
                    return problem
        return None
    if t == "array":
        if not isinstance(value, list):
            return f"field {path[:-1]!r} is not an array"
        items = schema.get("items", {})
        for i, v in enumerate(value):
            problem = _check_payload(v, items, f"{path[:-1]}[{i}].")
            if problem:
                return problem
        return None
    ok = {
        "number": lambda v: isinstance(v, int | float) and not isinstance(v, bool),
        "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
        "boolean": lambda v: isinstance(v, bool),
        "string": lambda v: isinstance(v, str),
    }.get(t)
    if ok is not None and not ok(value):
        return f"field {path[:-1]!r} is not of type {t}"
    return None


def _reject_constant(name: str) -> float:
    raise ValueError(name)


def _decode_payload(
    msg: Message,
    channel: Channel,
    schema: Schema | None,
    offset: int,
    expect: dict[str, tuple[str, dict]] | None,
) -> dict:
    topic = channel.topic
    if channel.message_encoding != "json":
        raise McapSchemaError(
            f"message encoding {channel.message_encoding!r} is not json", offset=offset, topic=topic
        )
    try:
        payload = json.loads(msg.data, parse_constant=_reject_constant)
    except ValueError as exc:
        if str(exc) in ("NaN", "Infinity", "-Infinity"):
            raise McapNonFiniteError(
                f"{exc} in payload at log_time {msg.log_time}", offset=offset, topic=topic
            ) from None
        raise McapSchemaError(
            f"payload is not valid JSON at log_time {msg.log_time}", offset=offset, topic=topic
        ) from None
    if not _all_finite(payload):
        raise McapNonFiniteError(
            f"non-finite number in payload at log_time {msg.log_time}", offset=offset, topic=topic
        )
    if expect is not None and topic in expect:
        name, json_schema = expect[topic]
        problem = _check_payload(payload, json_schema, "")
        if problem:
            raise McapSchemaError(f"{problem} at log_time {msg.log_time}", offset=offset, topic=topic)
    return payload


def _all_finite(v: Any) -> bool:
    if isinstance(v, float):
        return math.isfinite(v)
    if isinstance(v, dict):
        return all(_all_finite(x) for x in v.values())
    if isinstance(v, list):
        return all(_all_finite(x) for x in v)
    return True


def _check_schema(
    channel: Channel, schemas: dict[int, Schema], offset: int, expect: dict[str, tuple[str, dict]] | None
) -> Schema | None:
    schema = schemas.get(channel.schema_id)
    if channel.schema_id != 0 and schema is None:
        raise McapSchemaError(
            f"channel refers to unknown schema id {channel.schema_id}", offset=offset, topic=channel.topic
        )
    if expect is not None and channel.topic in expect and expect[channel.topic][0]:
        name = expect[channel.topic][0]
        if schema is None or schema.name != name or schema.encoding != "jsonschema":
            got = "none" if schema is None else f"{schema.name!r} ({schema.encoding})"
            raise McapSchemaError(
                f"schema is {got}, expected {name!r} (jsonschema)", offset=offset, topic=channel.topic
            )
    return schema


# ---------------------------------------------------------------------------------------------- reader


def read_mcap(
    path: str | os.PathLike,
    *,
    expect: dict[str, tuple[str, dict]] | None = TOPIC_SCHEMAS,
    allow_truncated: bool = False,
    topics: Iterable[str] | None = None,
) -> McapLog:
    """Read and validate a whole MCAP file.

    Every CRC is checked; the records must frame the file exactly (magic, header, data, DataEnd,
    summary, footer, magic). ``expect`` (topic -> (schema name, JSON schema)) is enforced for the
    topics it names that are present (an empty name accepts any schema name; see
    :data:`LENIENT_SCHEMAS`); ``None`` accepts any JSON channel. Log times must not decrease
    on any topic. ``allow_truncated=True`` returns the complete chunks of a file that ends early
    (``finished=False``) instead of raising :class:`McapTruncatedError`; corruption still raises.
    ``topics`` restricts decoding to those topics.

    Raises McapTruncatedError, McapCorruptError (McapCRCError), McapSchemaError, McapTimeOrderError,
    McapNonFiniteError -- all :class:`McapReadError` with ``offset``/``topic``/``path``.
    """
    p = str(path)
    try:
        data = Path(p).read_bytes()
    except OSError as exc:
        raise McapReadError(f"cannot read file: {exc.strerror}", path=p) from None
    try:
        return _read_bytes(data, expect, allow_truncated, None if topics is None else set(topics))
    except McapReadError as exc:
        exc.path = p
        exc.args = (f"{exc.args[0]} in {p}",)
        raise


def _read_bytes(data: bytes, expect, allow_truncated: bool, want: set[str] | None) -> McapLog:
    n = len(data)
    if n < len(MAGIC) or data[: len(MAGIC)] != MAGIC:
        if n < len(MAGIC) and MAGIC.startswith(data):
            raise McapTruncatedError("file ends inside the leading magic", offset=n)
        raise McapCorruptError("not an MCAP file (bad leading magic)", offset=0)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    out: dict[str, list[McapMessage]] = {}
    last_time: dict[str, int] = {}
    metadata: dict[str, dict[str, str]] = {}
    pos = len(MAGIC)
    n_chunks = 0
    seen_header = False
    in_summary = False
    summary_start = None
    last_good = pos

    def truncated(problem: str, at: int) -> McapLog:
        if allow_truncated:
            return McapLog(out, metadata, n_chunks, finished=False)
        raise McapTruncatedError(f"{problem}; last complete chunk ends at byte {last_good}", offset=at)

    while True:
        if pos == n:
            return truncated("file ends before the footer", pos)
        if pos + 9 > n:
            return truncated("file ends inside a record header", pos)
        op, length = _REC_HEAD.unpack_from(data, pos)
        if length > n - pos - 9:
            return truncated(f"record (opcode 0x{op:02x}) claims {length} bytes past the end of file", pos)
        body = data[pos + 9 : pos + 9 + length]
        if not seen_header:
            if op != _OP_HEADER:
                raise McapCorruptError("first record is not a header", offset=pos)
            _read_body(Header, body, pos, "header")
            seen_header = True
        elif op == _OP_CHUNK:
            if in_summary:
                raise McapCorruptError("chunk inside the summary section", offset=pos)
            content = _parse_chunk(data, pos, length)
            schemas.update(content.schemas)
            channels.update(content.channels)
            _collect(content, schemas, channels, expect, want, out, last_time)
            n_chunks += 1
            last_good = content.end
        elif op == _OP_SCHEMA:
            s = _read_body(Schema, body, pos, "schema")
            schemas.setdefault(s.id, s)
        elif op == _OP_CHANNEL:
            c = _read_body(Channel, body, pos, "channel")
            channels.setdefault(c.id, c)
        elif op == _OP_MESSAGE:
            if in_summary:
                raise McapCorruptError("message inside the summary section", offset=pos)
            m = _read_body(Message, body, pos, "message", length)
            _collect(
                _ChunkContent(pos, pos + 9 + length, {}, {}, [m]),
                schemas,
                channels,
                expect,
                want,
                out,
                last_time,
            )
            last_good = pos + 9 + length
        elif op == _OP_METADATA:
            md = _read_body(Metadata, body, pos, "metadata")
            metadata[md.name] = md.metadata
        elif op == _OP_DATA_END:
            if in_summary:
                raise McapCorruptError("second DataEnd record", offset=pos)
            de = _read_body(DataEnd, body, pos, "data end")
            if de.data_section_crc != 0 and zlib.crc32(data[:pos]) != de.data_section_crc:
                raise McapCRCError("data section CRC mismatch", offset=pos)
            in_summary = True
            summary_start = pos + 9 + length
        elif op == _OP_FOOTER:
            ft = _read_body(Footer, body, pos, "footer")
            end = pos + 9 + length
            if data[end:] != MAGIC:
                if len(data) - end < len(MAGIC) and MAGIC.startswith(data[end:]):
                    raise McapTruncatedError("file ends inside the trailing magic", offset=end)
                raise McapCorruptError("bad trailing magic after the footer", offset=end)
            if ft.summary_crc != 0:
                s0 = ft.summary_start if ft.summary_start else pos
                crc = zlib.crc32(data[s0:pos])
                crc = zlib.crc32(data[pos : pos + 9 + 16], crc)
                if crc != ft.summary_crc:
                    raise McapCRCError("summary CRC mismatch", offset=pos)
            if summary_start is None or (ft.summary_start not in (0, summary_start)):
                raise McapCorruptError("footer does not point at the summary section", offset=pos)
            return McapLog(out, metadata, n_chunks, finished=True)
        elif (
            op
            in (
                _OP_MESSAGE_INDEX,
                _OP_CHUNK_INDEX,
                _OP_STATISTICS,
                _OP_SUMMARY_OFFSET,
                _OP_ATTACHMENT,
                _OP_ATTACHMENT_INDEX,
                _OP_METADATA_INDEX,
            )
            or op >= 0x80
        ):
            pass  # indexes are rebuilt from the chunks; private records (>= 0x80) are skipped
        else:
            raise McapCorruptError(f"unknown record opcode 0x{op:02x}", offset=pos)
        pos += 9 + length


def _collect(content: _ChunkContent, schemas, channels, expect, want, out, last_time) -> None:
    checked: dict[int, Schema | None] = {}
    for m in content.messages:
        ch = channels.get(m.channel_id)
        if ch is None:
            raise McapSchemaError(f"message on unknown channel id {m.channel_id}", offset=content.offset)
        if want is not None and ch.topic not in want:
            continue
        if m.channel_id not in checked:
            checked[m.channel_id] = _check_schema(ch, schemas, content.offset, expect)
        prev = last_time.get(ch.topic)
        if prev is not None and m.log_time < prev:
            raise McapTimeOrderError(
                f"log time goes back from {prev} to {m.log_time} ns", offset=content.offset, topic=ch.topic
            )
        last_time[ch.topic] = m.log_time
        payload = _decode_payload(m, ch, checked[m.channel_id], content.offset, expect)
        out.setdefault(ch.topic, []).append(
            McapMessage(ch.topic, m.log_time, m.publish_time, m.sequence, payload, content.offset)
        )
