"""The controller's clock in the loop: virtual by default (modelled latency, bit-reproducible under
any CPU load), the wall clock as an option, and the deadline policy acting on the clock in use."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from mcap.reader import make_reader

from hil_emulator.clock import ControllerClock, LatencyModel
from hil_emulator.emulator import default_hardware, make_controller, record, replay, run_episode
from hil_emulator.mcap_io import read_mcap
from sim import load_system
from tests.cli_helpers import assert_one_line_error, run_cli

LOAD_S = 1.0  # s of the recordings compared under CPU load
NEAR_DEADLINE_NS = 50_000  # a deadline at the modelled mean: about half the calls miss it
NEAR_LATENCY = LatencyModel(mean_ns=50_000, std_ns=10_000, seed=11)
SLOW_LATENCY = LatencyModel(mean_ns=3_000_000)  # 3 ms: over the 2 ms deadline on every call
SKIP_LATENCY = LatencyModel(mean_ns=1_900_000, std_ns=300_000, seed=5)  # ~37 % of the calls late
SHORT_S = 0.3  # s of the other episodes


@pytest.fixture(scope="module")
def furuta():
    return load_system("furuta")


@pytest.fixture(scope="module")
def plant(furuta):
    from sim.rigid_body import rigid_body_model

    return rigid_body_model(furuta)


def _messages(path, topic: str) -> list[tuple[int, bytes]]:
    """(log time, message bytes) of ``topic``, read with the official mcap reader."""
    with open(path, "rb") as f:
        return [(m.log_time, m.data) for _, _, m in make_reader(f).iter_messages(topics=[topic])]


def _record(furuta, plant, path, **kw) -> dict:
    hw = default_hardware(furuta, seed=3, noise=True, jitter_ns=20_000, drop_prob=0.02)
    _, summary = record(
        furuta, "energy", "analytic", kw.pop("duration", SHORT_S), path, hardware=hw, plant_model=plant, **kw
    )
    return summary


def test_virtual_clock_recordings_are_byte_identical_under_cpu_load(furuta, plant, tmp_path):
    """The same run twice, the second while another process spins on the CPU: /sensors and /command
    are the same bytes. The deadline sits at the modelled latency's mean, so about half the calls miss
    it under "hold" -- were the deadline measured, the misses (and so the trajectory) would follow the
    load."""
    kw = dict(duration=LOAD_S, latency=NEAR_LATENCY, deadline_ns=NEAR_DEADLINE_NS, deadline_policy="hold")
    quiet = _record(furuta, plant, tmp_path / "quiet.mcap", **kw)
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        loaded = _record(furuta, plant, tmp_path / "loaded.mcap", **kw)
    finally:
        hog.kill()
        hog.wait()
    assert 0 < quiet["deadline_misses"] < quiet["controller_calls"]  # the policy did act
    assert loaded["deadline_misses"] == quiet["deadline_misses"]
    for topic in ("/sensors", "/command"):
        a, b = _messages(tmp_path / "quiet.mcap", topic), _messages(tmp_path / "loaded.mcap", topic)
        assert len(a) > 0 and a == b, topic


def test_a_modelled_too_slow_controller_misses_every_deadline(furuta, plant):
    """Virtual clock, a modelled 3 ms controller, policy "hold": every result is late, so the
    actuator never gets a command."""
    hw = default_hardware(furuta)
    ctl = make_controller("energy", furuta.analytic(), hw, "furuta")
    res = run_episode(
        furuta, ctl, hw, SHORT_S, plant_model=plant, clock=ControllerClock("virtual", SLOW_LATENCY)
    )
    assert res.controller_calls > 0 and res.deadline_misses == res.controller_calls
    assert not res.u.any()
    assert res.modelled_latency["p50_us"] == SLOW_LATENCY.mean_ns / 1e3


def test_timing_topic_has_the_modelled_and_the_measured_time(furuta, plant, tmp_path):
    _record(furuta, plant, tmp_path / "r.mcap", latency=LatencyModel(mean_ns=70_000))
    timing = [m.payload for m in read_mcap(tmp_path / "r.mcap").topic("/controller/timing")]
    assert timing and all(t["modelled_ns"] == 70_000 == t["duration_ns"] for t in timing)
    assert all(t["measured_ns"] > 0 for t in timing)


def test_wall_clock_puts_the_measured_time_under_the_deadline(furuta, plant, tmp_path):
    _record(furuta, plant, tmp_path / "w.mcap", clock="wall")
    timing = [m.payload for m in read_mcap(tmp_path / "w.mcap").topic("/controller/timing")]
    assert timing and all(t["duration_ns"] == t["measured_ns"] for t in timing)


def test_run_metadata_names_the_clock_and_the_latency_model(furuta, plant, tmp_path):
    _record(furuta, plant, tmp_path / "m.mcap", latency=NEAR_LATENCY, deadline_ns=NEAR_DEADLINE_NS)
    run = read_mcap(tmp_path / "m.mcap", topics=()).metadata["run"]
    assert run["clock"] == "virtual" and run["deadline_ns"] == str(NEAR_DEADLINE_NS)
    assert LatencyModel.from_metadata(run) == NEAR_LATENCY


def test_replay_skips_the_calls_the_recording_skipped(furuta, plant, tmp_path):
    """Policy "skip" with a sampled latency near the deadline: the replay, on the recording's clock,
    latency model and policy, skips the same calls and reproduces every command bit for bit."""
    rec = tmp_path / "skip.mcap"
    summary = _record(furuta, plant, rec, latency=SKIP_LATENCY, deadline_policy="skip")
    assert summary["deadline_misses"] > 0
    res = replay(rec, make_controller("energy", furuta.analytic(), default_hardware(furuta), "furuta"))
    assert res.identical and res.controller_calls == summary["controller_calls"]
    assert res.n_samples > res.controller_calls  # calls were skipped


def test_cli_modelled_slow_controller_fails_deadline_health(tmp_path, capsys):
    out = tmp_path / "slow.mcap"
    res = run_cli(
        capsys,
        "hil",
        "record",
        "--system",
        "furuta",
        "--controller",
        "energy",
        "--duration",
        SHORT_S,
        "--latency-us",
        3000,
        "--out",
        out,
    )
    assert_one_line_error(res, "missed", "--max-miss-fraction", rc=1)
    summary = json.loads(res.out.strip().splitlines()[-1])
    assert summary["clock"] == "virtual" and summary["deadline_miss_fraction"] == 1.0
    assert summary["deadline_check"]["passed"] is False and out.is_file()


@pytest.mark.parametrize(("option", "value"), [("--latency-us", -1), ("--latency-std-us", "nan")])
def test_cli_rejects_a_bad_latency(tmp_path, capsys, option, value):
    res = run_cli(
        capsys,
        "hil",
        "record",
        "--system",
        "furuta",
        "--controller",
        "zero",
        option,
        value,
        "--out",
        tmp_path / "x.mcap",
    )
    assert_one_line_error(res, option)
    assert not (tmp_path / "x.mcap").exists()
