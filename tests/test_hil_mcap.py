"""MCAP I/O of the HIL emulator: round trip, crash safety, corruption handling, salvage."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from hil_emulator.errors import (
    McapCorruptError,
    McapCRCError,
    McapNonFiniteError,
    McapReadError,
    McapSchemaError,
    McapTimeOrderError,
    McapTruncatedError,
)
from hil_emulator.mcap_io import TICK_NS, TOPIC_SCHEMAS, McapLogWriter, read_mcap
from hil_emulator.mcap_salvage import find_chunks, salvage
from sim.errors import DelanError, NonFiniteError

N_TICKS = 200  # 0.4 s -> 8 chunks of 50 ticks
TICKS_PER_CHUNK = 50
N_FLIPS = 120  # random single-byte corruptions tried
SEED = 7


def _payloads(k: int) -> dict[str, dict]:
    rng = np.random.default_rng(k)
    q = rng.normal(size=2).tolist()
    return {
        "/sensors": {"tick": k, "stamp_ns": k * TICK_NS + 17, "counts": [k, -3 * k], "q": q},
        "/command": {"tick": k, "u": [float(rng.normal())], "tau_des": [1 / 3, -2.0e-7]},
        "/truth": {"tick": k, "q": q, "qd": rng.normal(size=2).tolist(), "tau": [0.1, 0.0]},
        "/controller/timing": {"tick": k, "duration_ns": 1234 + k, "deadline_miss": k % 17 == 0},
    }


def _record(path, n_ticks: int = N_TICKS, finish: bool = True) -> Path:
    """Record ``n_ticks``; returns the file (``finish=False``: killed, the partial ``<path>.tmp``)."""
    w = McapLogWriter(path, metadata={"run": {"system": "test"}})
    for k in range(n_ticks):
        for topic, payload in _payloads(k).items():
            w.write(topic, k * TICK_NS, payload)
        if k % 40 == 3:
            w.write("/events", k * TICK_NS, {"tick": k, "kind": "note", "detail": f"tick {k}"})
    w.close() if finish else w.abort()
    return Path(path) if finish else Path(w.partial_path)


def _ticks(log, topic: str = "/sensors") -> list[int]:
    return [m.payload["tick"] for m in log.topic(topic)]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("mcap") / "rec.mcap"
    _record(path)
    data = path.read_bytes()
    return path, data, find_chunks(data)


def test_round_trip_is_bit_exact(recording):
    path, _, _ = recording
    log = read_mcap(path)
    assert log.finished and log.n_chunks == N_TICKS // TICKS_PER_CHUNK
    assert log.metadata == {"run": {"system": "test"}}
    for topic in ("/sensors", "/command", "/truth", "/controller/timing"):
        msgs = log.topic(topic)
        assert [m.log_time for m in msgs] == [k * TICK_NS for k in range(N_TICKS)]
        for k, m in enumerate(msgs):
            assert m.payload == _payloads(k)[topic]  # float repr round trip: exact equality


def test_file_is_standard_mcap(recording):
    path, _, _ = recording
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        msgs = list(reader.iter_messages(topics=["/command"]))
    assert topics == set(TOPIC_SCHEMAS)
    assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
    assert len(msgs) == N_TICKS
    assert json.loads(msgs[5][2].data) == _payloads(5)["/command"]


def test_chunks_are_self_contained_and_short(recording):
    _, _, chunks = recording
    assert len(chunks) == N_TICKS // TICKS_PER_CHUNK
    for c in chunks:
        assert {ch.topic for ch in c.channels.values()} == set(TOPIC_SCHEMAS)
        span = max(m.log_time for m in c.messages) - min(m.log_time for m in c.messages)
        assert span < 100_000_000  # a killed recorder loses < 100 ms


def _cut_points(data: bytes, chunks) -> list[int]:
    cuts = set()
    for c in chunks:
        for p in (c.offset, c.offset + 1, c.offset + 9, (c.offset + c.end) // 2, c.end - 1, c.end, c.end + 5):
            cuts.add(p)
    cuts.update({0, 3, 8, 20, len(data) - 1, len(data) - 8, len(data) - 30})
    return sorted(p for p in cuts if 0 <= p < len(data))


def test_truncation_never_loses_a_complete_chunk(recording, tmp_path):
    _, data, chunks = recording
    for cut in _cut_points(data, chunks):
        p = tmp_path / "cut.mcap"
        p.write_bytes(data[:cut])
        with pytest.raises((McapTruncatedError, McapCorruptError)):
            read_mcap(p)
        complete = [c for c in chunks if c.end <= cut]
        n_expected = len(complete) * TICKS_PER_CHUNK
        if cut >= 8:
            with pytest.raises(McapTruncatedError) as info:
                read_mcap(p)
            assert info.value.offset is not None and info.value.offset <= cut
        if not complete:
            with pytest.raises((McapTruncatedError, McapCorruptError)):
                salvage(p, tmp_path / "ok.mcap")
            continue
        report = salvage(p, tmp_path / "ok.mcap")
        assert report.chunks_recovered == len(complete)
        assert _ticks(read_mcap(tmp_path / "ok.mcap")) == list(range(n_expected))


def test_killed_recorder_keeps_every_flushed_chunk(tmp_path):
    p = _record(tmp_path / "killed.mcap", n_ticks=137, finish=False)
    assert p.name == "killed.mcap.tmp" and not (tmp_path / "killed.mcap").exists()
    with pytest.raises(McapTruncatedError):
        read_mcap(p)
    partial = read_mcap(p, allow_truncated=True)
    assert not partial.finished
    assert _ticks(partial) == list(range(100))  # ticks 100..136 were in the unflushed chunk (74 ms)
    salvage(p, tmp_path / "ok.mcap")
    assert _ticks(read_mcap(tmp_path / "ok.mcap")) == list(range(100))


def test_random_byte_flips_raise_read_errors_and_salvage_keeps_intact_chunks(recording, tmp_path):
    _, data, chunks = recording
    rng = np.random.default_rng(SEED)
    for offset in rng.choice(len(data), size=N_FLIPS, replace=False):
        bad = bytearray(data)
        bad[offset] ^= 1 << int(rng.integers(8))
        p = tmp_path / "flip.mcap"
        p.write_bytes(bytes(bad))
        with pytest.raises(McapReadError):  # every byte of a finished file is covered by a CRC
            read_mcap(p)
        intact = [c for c in chunks if not (c.offset <= offset < c.end)]
        report = salvage(p, tmp_path / "ok.mcap")
        got = set(_ticks(read_mcap(tmp_path / "ok.mcap")))
        for c in intact:
            ticks = {json.loads(m.data)["tick"] for m in c.messages if m.channel_id == 1}
            assert ticks <= got, f"flip at {offset} lost the chunk at {c.offset}"
        assert report.chunks_recovered >= len(intact)


def test_chunk_crc_error_names_offset(recording, tmp_path):
    _, data, chunks = recording
    bad = bytearray(data)
    bad[chunks[2].offset + 200] ^= 0xFF
    p = tmp_path / "crc.mcap"
    p.write_bytes(bytes(bad))
    with pytest.raises(McapCRCError) as info:
        read_mcap(p)
    assert info.value.offset == chunks[2].offset
    assert f"byte offset {chunks[2].offset}" in str(info.value)


def test_wrong_schema_is_its_own_error(tmp_path):
    topics = dict(TOPIC_SCHEMAS)
    topics["/sensors"] = ("some.other.Schema", TOPIC_SCHEMAS["/sensors"][1])
    p = tmp_path / "schema.mcap"
    with McapLogWriter(p, topics) as w:
        w.write("/sensors", 0, _payloads(0)["/sensors"])
    with pytest.raises(McapSchemaError) as info:
        read_mcap(p)
    assert info.value.topic == "/sensors"
    assert read_mcap(p, expect=None).topic("/sensors")[0].payload == _payloads(0)["/sensors"]


def test_payload_violating_schema_is_schema_error(tmp_path):
    p = tmp_path / "field.mcap"
    with McapLogWriter(p) as w:
        w.write("/sensors", 0, {"tick": 0, "stamp_ns": 0, "counts": [1.5], "q": [0.0]})
    with pytest.raises(McapSchemaError, match="counts"):
        read_mcap(p)


def test_non_monotonic_log_time_is_its_own_error(tmp_path):
    p = tmp_path / "time.mcap"
    with McapLogWriter(p) as w:
        w.write("/command", 2 * TICK_NS, _payloads(2)["/command"])
        w.write("/command", 1 * TICK_NS, _payloads(1)["/command"])
    with pytest.raises(McapTimeOrderError) as info:
        read_mcap(p)
    assert info.value.topic == "/command"


@pytest.mark.parametrize("literal", [b"NaN", b"Infinity", b"1e999"])
def test_nan_payload_is_its_own_error(tmp_path, literal):
    p = tmp_path / "nan.mcap"
    with McapLogWriter(p) as w:
        w.write_raw("/truth", 0, b'{"tick":0,"q":[' + literal + b'],"qd":[0.0],"tau":[0.0]}')
    with pytest.raises(McapNonFiniteError) as info:
        read_mcap(p)
    assert info.value.topic == "/truth"
    assert isinstance(info.value, NonFiniteError) and isinstance(info.value, DelanError)


def test_writer_refuses_nan(tmp_path):
    with McapLogWriter(tmp_path / "w.mcap") as w, pytest.raises(NonFiniteError, match="/truth"):
        w.write("/truth", 0, {"tick": 0, "q": [float("nan")], "qd": [0.0], "tau": [0.0]})


@pytest.mark.parametrize(
    ("content", "error"),
    [(b"", McapTruncatedError), (b"hello world, not mcap", McapCorruptError), (None, McapReadError)],
)
def test_unreadable_inputs(tmp_path, content, error):
    p = tmp_path / "x.mcap"
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(error):
        read_mcap(p)


def _foreign_recording(path, n: int = 300) -> None:
    """A log from another recorder: the official mcap Writer, zstd chunks, other schema names."""
    from mcap.writer import CompressionType, Writer

    with open(path, "wb") as f:
        w = Writer(f, chunk_size=4096, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema("robot/JointState", "jsonschema", b'{"type":"object"}')
        cid = w.register_channel("/sensors", "json", sid)
        for k in range(n):
            msg = {"stamp_ns": k * TICK_NS + 11, "q": [0.001 * k, -0.002 * k], "effort": [0.0, 0.0]}
            w.add_message(cid, k * TICK_NS, json.dumps(msg).encode(), k * TICK_NS)
        w.finish()


def test_foreign_recording_needs_lenient_schemas(tmp_path):
    from hil_emulator.mcap_io import LENIENT_SCHEMAS

    p = tmp_path / "robot.mcap"
    _foreign_recording(p)
    with pytest.raises(McapSchemaError, match="robot/JointState"):
        read_mcap(p)
    log = read_mcap(p, expect=LENIENT_SCHEMAS)
    assert log.finished and [m.payload["stamp_ns"] for m in log.topic("/sensors")][:2] == [11, TICK_NS + 11]


def test_foreign_recording_salvage_after_truncation(tmp_path):
    p = tmp_path / "robot.mcap"
    _foreign_recording(p)
    data = p.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) * 2 // 3])
    report = salvage(tmp_path / "cut.mcap", tmp_path / "ok.mcap")
    got = read_mcap(tmp_path / "ok.mcap", expect=None).topic("/sensors")
    assert report.chunks_recovered >= 1 and len(got) > 0
    assert [m.log_time for m in got] == [k * TICK_NS for k in range(len(got))]


def test_salvage_report_accounts_for_lost_bytes(recording, tmp_path):
    path, data, chunks = recording
    assert salvage(path, tmp_path / "ok.mcap").as_dict()["unrecovered_bytes"] == 0
    bad = bytearray(data)
    bad[chunks[1].offset + 300] ^= 0x10
    (tmp_path / "bad.mcap").write_bytes(bytes(bad))
    report = salvage(tmp_path / "bad.mcap", tmp_path / "ok2.mcap").as_dict()
    assert report["chunks_recovered"] == len(chunks) - 1
    assert report["first_unrecovered_offset"] == chunks[1].offset
    assert report["unrecovered_bytes"] >= chunks[1].end - chunks[1].offset


# ---------------------------------------------------------------------------------------------- issue 14

RESULT_META = {"ticks": "200", "stop_reason": "null"}


def _official_metadata(path) -> dict[str, dict[str, str]]:
    """Metadata as the official mcap reader (and Foxglove) sees it: through the MetadataIndex records."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.metadata_count == len(reader.get_summary().metadata_indexes)
        return {m.name: dict(m.metadata) for m in reader.iter_metadata()}


def test_finished_recording_indexes_its_metadata(recording):
    path, _, _ = recording
    assert _official_metadata(path) == {"run": {"system": "test"}}


def test_metadata_added_later_is_indexed_and_read(tmp_path):
    p = tmp_path / "m.mcap"
    with McapLogWriter(p, metadata={"run": {"system": "test"}}) as w:
        for k in range(120):
            w.write("/sensors", k * TICK_NS, _payloads(k)["/sensors"])
        w.add_metadata("result", RESULT_META)
        w.write("/sensors", 120 * TICK_NS, _payloads(120)["/sensors"])
    expected = {"run": {"system": "test"}, "result": RESULT_META}
    assert read_mcap(p).metadata == expected == _official_metadata(p)
    assert _ticks(read_mcap(p)) == list(range(121))


def test_writer_leaves_the_target_untouched_until_it_is_finished(tmp_path):
    p = tmp_path / "r.mcap"
    p.write_bytes(b"earlier recording")
    w = McapLogWriter(p)
    w.write("/sensors", 0, _payloads(0)["/sensors"])
    w.flush()
    assert p.read_bytes() == b"earlier recording" and Path(w.partial_path).stat().st_size > 0
    w.close()
    assert _ticks(read_mcap(p)) == [0] and not Path(w.partial_path).exists()


def test_an_exception_keeps_the_finished_recording_under_its_temporary_name(tmp_path):
    p = tmp_path / "r.mcap"
    with pytest.raises(RuntimeError), McapLogWriter(p) as w:
        w.write("/sensors", 0, _payloads(0)["/sensors"])
        raise RuntimeError("the run failed")
    assert not p.exists()
    assert _ticks(read_mcap(w.partial_path)) == [0]  # finished, readable without salvage


def test_a_second_writer_of_the_same_recording_is_refused(tmp_path):
    from sim.errors import RunLockedError

    w = McapLogWriter(tmp_path / "r.mcap")
    with pytest.raises(RunLockedError, match="another process"):
        McapLogWriter(tmp_path / "r.mcap")
    w.close()


def test_salvage_keeps_the_metadata_of_an_intact_file(recording, tmp_path):
    path, _, _ = recording
    report = salvage(path, tmp_path / "ok.mcap")
    assert read_mcap(tmp_path / "ok.mcap").metadata == {"run": {"system": "test"}}
    assert _official_metadata(tmp_path / "ok.mcap") == {"run": {"system": "test"}}
    assert report.metadata_recovered == ["run"]


def test_salvage_keeps_the_metadata_of_a_killed_recording(tmp_path):
    w = McapLogWriter(tmp_path / "k.mcap", metadata={"run": {"system": "test"}})
    for k in range(120):
        w.write("/sensors", k * TICK_NS, _payloads(k)["/sensors"])
        if k == 60:
            w.add_metadata("checkpoint", {"tick": "60"})  # between chunks
    w.abort()
    salvage(w.partial_path, tmp_path / "ok.mcap")
    expected = {"run": {"system": "test"}, "checkpoint": {"tick": "60"}}
    assert read_mcap(tmp_path / "ok.mcap").metadata == expected


def test_salvaged_recording_replays_without_naming_its_system(tmp_path, capsys):
    from experiments.cli import main

    rec, sal = tmp_path / "F.mcap", tmp_path / "S.mcap"
    args = ["--controller", "energy", "--duration", "0.2", "--deadline-policy", "log"]
    assert main(["hil", "record", "--system", "furuta", *args, "--out", str(rec)]) == 0
    assert main(["hil", "salvage", "--in", str(rec), "--out", str(sal)]) == 0
    assert read_mcap(sal).metadata["run"] == read_mcap(rec).metadata["run"]
    capsys.readouterr()
    assert main(["hil", "replay", "--in", str(sal), "--controller", "energy", "--require-identical"]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["identical"] is True


def test_a_killed_recording_salvages_into_its_own_target(tmp_path, capsys):
    from experiments.cli import main

    w = McapLogWriter(tmp_path / "k.mcap", metadata={"run": {"system": "test"}})
    for k in range(120):
        w.write("/sensors", k * TICK_NS, _payloads(k)["/sensors"])
    w.abort()
    partial_bytes = Path(w.partial_path).read_bytes()
    assert main(["hil", "salvage", "--in", w.partial_path, "--out", str(tmp_path / "k.mcap")]) == 0
    assert _ticks(read_mcap(tmp_path / "k.mcap")) == list(range(100))  # the flushed chunks
    assert Path(w.partial_path).read_bytes() == partial_bytes  # the input is kept as it was
    assert sorted(p.name for p in tmp_path.iterdir()) == ["k.mcap", "k.mcap.tmp"]


KILL_AFTER_BYTES = 50_000  # the recorder is SIGKILLed once its partial file has this many bytes


@pytest.mark.slow  # a `delan` process of its own (imports, Newton) and a real SIGKILL
def test_sigkilled_recorder_leaves_a_salvageable_partial_and_no_target(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "r.mcap"
    cmd = [sys.executable, "-m", "experiments.cli", "hil", "record", "--system", "furuta", "--controller",
           "energy", "--duration", "60", "--deadline-policy", "log", "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    partial = tmp_path / "r.mcap.tmp"
    deadline = time.monotonic() + 300
    while not (partial.exists() and partial.stat().st_size > KILL_AFTER_BYTES):
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not out.exists()
    report = salvage(partial, tmp_path / "ok.mcap")
    log = read_mcap(tmp_path / "ok.mcap")
    assert report.chunks_recovered >= 1 and log.metadata["run"]["system"] == "furuta"
    assert _ticks(log) == list(range(len(log.topic("/sensors"))))
