"""Closed loop, controllers, record/replay, offline pipeline and the `delan hil` commands."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from experiments.cli import main as delan
from hil_emulator.clock import ControllerClock
from hil_emulator.controllers import EnergySwingUpController, wam_reference
from hil_emulator.emulator import (
    default_hardware,
    make_controller,
    record,
    replay,
    resolve_model,
    run_episode,
)
from hil_emulator.errors import EnergyNotAvailableError
from hil_emulator.mcap_io import TICK_NS, read_mcap
from hil_emulator.pipeline import mcap_to_dataset
from sim import load_system
from sim.rigid_body import rigid_body_model

SWING_UP_S = {"furuta": 5.0, "cartpole": 9.0}  # episode lengths; swing-up takes ~1.4 s and ~6.5 s
WAM_TRACK_S = 1.0  # s of WAM tracking (the Newton plant runs at ~0.2x real time on 2 shared cores)
WAM_MAX_ERROR = 0.02  # rad, max tracking error per joint
PIPELINE_QD_RTOL = 0.05  # relative RMS error of the filtered finite-difference qd against truth
REPLAY_S = 1.5


@pytest.fixture(scope="module")
def systems():
    return {name: load_system(name) for name in ("furuta", "cartpole", "wam4")}


def _plant(system):
    """The episodes' plant: run_episode's default, the robot's float64 rigid-body model
    (single-state Warp path, ~4x faster than the closed form's batched numpy path)."""
    return rigid_body_model(system)


def _episode(system, duration, controller="energy", writer_path=None, **hw_kw):
    hw = default_hardware(system, **hw_kw)
    model = resolve_model("analytic", system)
    ctl = make_controller(controller, model, hw, system.name)
    if writer_path is not None:
        return record(
            system,
            controller,
            "analytic",
            duration,
            writer_path,
            hardware=hw,
            deadline_policy="log",
            plant_model=_plant(system),
        )
    return run_episode(system, ctl, hw, duration, deadline_policy="log", plant_model=_plant(system)), ctl


@pytest.mark.parametrize("name", ["furuta", "cartpole"])
def test_swing_up_succeeds_despite_quantisation_and_stiction(systems, name):
    result, _ = _episode(systems[name], SWING_UP_S[name])
    su = result.swing_up()
    assert result.stop_reason is None
    assert su["swing_up"], su
    assert su["final_angle_error_rad"] < 0.05


@pytest.mark.parametrize(
    "hw_kw",
    [
        {"noise": True, "jitter_ns": 20_000, "drop_prob": 0.01},
        {"sensor_delay_ticks": 1, "actuator_delay_ticks": 1},
    ],
    ids=["noise-jitter-drops", "delays"],
)
@pytest.mark.parametrize("name", ["furuta", "cartpole"])
def test_swing_up_with_imperfect_sensing(systems, name, hw_kw):
    result, _ = _episode(systems[name], SWING_UP_S[name] + 2, **hw_kw)
    assert result.swing_up()["swing_up"], result.swing_up()


def test_wam_tracks_its_cosine_reference(systems):
    result, ctl = _episode(systems["wam4"], WAM_TRACK_S, controller="id")
    assert result.stop_reason is None
    err = result.tracking(wam_reference(), skip_s=0.1)
    assert max(err["max_error_rad"]) < WAM_MAX_ERROR, err
    # the reference really moves: the plant follows a non-trivial trajectory
    assert np.ptp(result.q, axis=0).max() > 0.05


def test_safety_stop_is_a_result_not_an_exception(systems):
    s = systems["furuta"]
    hw = default_hardware(s)
    ctl = make_controller("zero", None, hw, "furuta")
    ctl.u[:] = 5.0  # full voltage: the arm runs into its 2.3 rad limit
    result = run_episode(s, ctl, hw, 5.0)
    assert result.stop_reason.startswith("position limit: theta")
    assert result.ticks < 2500
    assert result.events[-1][1] == "safety_stop"


class _Diverging:
    """A plant model that returns NaN accelerations after ``after`` forward calls."""

    def __init__(self, model, after):
        self.model, self.after, self.calls, self.n_dof = model, after, 0, model.n_dof

    def forward(self, q, qd, tau):
        self.calls += 1
        out = self.model.forward(q, qd, tau)
        return out * np.nan if self.calls > self.after else out

    def mass_matrix(self, q):
        raise NotImplementedError  # keeps the plant on the generic (batched numpy) path


def test_plant_divergence_stops_the_episode_and_keeps_the_log(systems, tmp_path):
    from hil_emulator.mcap_io import McapLogWriter

    s = systems["furuta"]
    hw = default_hardware(s, friction=False)
    ctl = make_controller("energy", s.analytic(), hw, "furuta")
    with McapLogWriter(tmp_path / "d.mcap") as w:
        result = run_episode(s, ctl, hw, 1.0, plant_model=_Diverging(s.analytic(), 400), writer=w)
    assert result.stop_reason.startswith("plant diverged")
    log = read_mcap(tmp_path / "d.mcap")
    assert log.topic("/events")[-1].payload["kind"] == "safety_stop"
    assert len(log.topic("/truth")) == result.ticks


class _SlowController:
    """Wraps a controller and sleeps past the deadline on chosen calls."""

    def __init__(self, inner, slow_calls):
        self.inner, self.slow, self.calls = inner, set(slow_calls), 0

    def reset(self):
        self.inner.reset()
        self.calls = 0

    def step(self, stamp_ns, q):
        self.calls += 1
        if self.calls in self.slow:
            time.sleep(0.003)
        return self.inner.step(stamp_ns, q)


@pytest.mark.parametrize("policy", ["hold", "skip"])
def test_wall_clock_deadline_miss_is_counted_and_policy_applied(systems, policy):
    s = systems["furuta"]
    hw = default_hardware(s)
    ctl = _SlowController(make_controller("energy", s.analytic(), hw, "furuta"), slow_calls={10, 20})
    result = run_episode(s, ctl, hw, 0.2, deadline_policy=policy, clock=ControllerClock("wall"))
    assert result.deadline_misses >= 2
    kinds = [e[1] for e in result.events]
    assert kinds.count("deadline_miss") == result.deadline_misses
    if policy == "skip":
        assert kinds.count("deadline_skip") >= 2 and ctl.calls < 100
    else:
        assert ctl.calls == 100 and result.u[9, 0] == result.u[8, 0]  # call 10 (tick 9) was late: held


class _NoEnergy:
    """A model like the FF-NN: dynamics but no energy."""

    def __init__(self, model):
        self.model = model
        self.n_dof = model.n_dof

    def __getattr__(self, name):
        return getattr(self.model, name)

    def energy(self, q, qd):
        raise NotImplementedError("a feed-forward network has no energy")


def test_energy_controller_without_energy_raises(systems):
    s = systems["furuta"]
    hw = default_hardware(s)
    with pytest.raises(EnergyNotAvailableError, match="energy not available"):
        EnergySwingUpController(_NoEnergy(s.analytic()), hw.actuator.law, gains=None)


@pytest.mark.parametrize("hw_kw", [{}, {"noise": True, "jitter_ns": 30_000, "drop_prob": 0.05}])
def test_replay_through_the_same_controller_is_bit_exact(systems, tmp_path, hw_kw):
    s = systems["furuta"]
    rec = tmp_path / "rec.mcap"
    _episode(s, REPLAY_S, writer_path=rec, **hw_kw)
    ctl = make_controller("energy", s.analytic(), default_hardware(s), "furuta")
    out = tmp_path / "rep.mcap"
    res = replay(rec, ctl, out)
    assert res.identical and res.n_compared == len(read_mcap(rec).topic("/command"))
    if hw_kw:
        assert res.gaps > 0 and res.stamp_jitter_ns > 0
    new = read_mcap(out)
    assert [m.payload["u"] for m in new.topic("/command")] == [
        m.payload["u"] for m in read_mcap(rec).topic("/command")
    ]


def test_replay_detects_a_different_controller(systems, tmp_path):
    s = systems["furuta"]
    rec = tmp_path / "rec.mcap"
    _episode(s, REPLAY_S, writer_path=rec)
    ctl = make_controller("energy", s.analytic(), default_hardware(s), "furuta")
    ctl.gains = type(ctl.gains)(**{**ctl.gains.__dict__, "a_max": ctl.gains.a_max * 1.01})
    res = replay(rec, ctl)
    assert not res.identical and res.max_abs_diff > 0


def test_recording_has_deterministic_log_times(systems, tmp_path):
    rec = tmp_path / "rec.mcap"
    _, summary = _episode(systems["furuta"], 0.5, writer_path=rec)
    log = read_mcap(rec)
    assert [m.log_time for m in log.topic("/truth")] == [k * TICK_NS for k in range(250)]
    assert log.metadata["run"]["system"] == "furuta"
    assert summary["ticks"] == 250 and "swing_up" in summary


def test_same_seed_gives_identical_recordings(systems, tmp_path):
    s = systems["cartpole"]
    for name in ("a.mcap", "b.mcap"):
        hw = default_hardware(s, seed=4, noise=True, jitter_ns=10_000, drop_prob=0.02)
        record(s, "energy", "analytic", 0.6, tmp_path / name, hardware=hw, deadline_policy="log")
    a, b = read_mcap(tmp_path / "a.mcap"), read_mcap(tmp_path / "b.mcap")
    for topic in ("/sensors", "/truth", "/command"):
        assert [m.payload for m in a.topic(topic)] == [m.payload for m in b.topic(topic)]


def test_pipeline_recovers_velocities(systems, tmp_path):
    rec = tmp_path / "rec.mcap"
    _episode(systems["cartpole"], 3.0, writer_path=rec)
    arrays, meta = mcap_to_dataset(rec, cutoff_hz=20.0)
    truth = read_mcap(rec).topic("/truth")
    qd_true = np.array([m.payload["qd"] for m in truth])[meta["edge_trim"] : -meta["edge_trim"]]
    assert arrays["q"].shape == arrays["qd"].shape == arrays["qdd"].shape == arrays["tau"].shape
    n = min(len(qd_true), len(arrays["qd"]))
    rel = np.sqrt(((arrays["qd"][:n] - qd_true[:n]) ** 2).mean(0)) / np.sqrt((qd_true[:n] ** 2).mean(0))
    assert (rel < PIPELINE_QD_RTOL).all(), rel


def test_pipeline_writes_a_loadable_data_set(systems, tmp_path):
    from hil_emulator.pipeline import save_mcap_dataset
    from sim.datasets import load_dataset

    rec = tmp_path / "rec.mcap"
    _episode(systems["furuta"], 1.0, writer_path=rec)
    save_mcap_dataset(rec, tmp_path / "d.npz")
    ds = load_dataset(tmp_path / "d.npz")
    assert ds.meta["system"] == "furuta" and ds.arrays["qdd"].shape == ds.arrays["q"].shape


def test_cli_record_replay_salvage(tmp_path, capsys):
    rec, rep, ok = tmp_path / "F.mcap", tmp_path / "G.mcap", tmp_path / "OK.mcap"
    args = [
        "hil",
        "record",
        "--system",
        "furuta",
        "--controller",
        "energy",
        "--model",
        "analytic",
        "--duration",
        "0.5",
        "--out",
        str(rec),
        "--deadline-policy",
        "log",
    ]
    assert delan(args) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["ticks"] == 250 and "deadline_misses" in summary and "swing_up" in summary
    assert (
        delan(
            [
                "hil",
                "replay",
                "--in",
                str(rec),
                "--controller",
                "energy",
                "--out",
                str(rep),
                "--require-identical",
            ]
        )
        == 0
    )
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["identical"] is True
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(rec.read_bytes()[: len(rec.read_bytes()) // 2])
    assert delan(["hil", "salvage", "--in", str(broken), "--out", str(ok)]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["chunks_recovered"] >= 1


@pytest.mark.parametrize("command", ["replay", "salvage"])
@pytest.mark.parametrize("content", [None, b"", b"garbage bytes", "truncated"])
def test_cli_unreadable_input_is_one_line_error(tmp_path, capsys, command, content):
    bad = tmp_path / "bad.mcap"
    if content == "truncated":
        rec = tmp_path / "rec.mcap"
        _episode(load_system("furuta"), 0.3, writer_path=rec)
        bad.write_bytes(rec.read_bytes()[:-100])
    elif content is not None:
        bad.write_bytes(content)
    extra = ["--controller", "energy", "--system", "furuta"] if command == "replay" else []
    rc = delan(["hil", command, "--in", str(bad), "--out", str(tmp_path / "o.mcap"), *extra])
    err = capsys.readouterr().err
    if command == "salvage" and content == "truncated":
        assert rc == 0  # salvage recovers what it can
        return
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("delan: error:") and "Traceback" not in err


def _foreign_recording(path, n: int = 300) -> None:
    """A log from another recorder (the official mcap Writer, zstd, other schema names, no /command)."""
    from mcap.writer import CompressionType, Writer

    with open(path, "wb") as f:
        w = Writer(f, chunk_size=4096, compression=CompressionType.ZSTD)
        w.start()
        cid = w.register_channel(
            "/sensors", "json", w.register_schema("robot/JointState", "jsonschema", b"{}")
        )
        for k in range(n):
            msg = {"stamp_ns": k * TICK_NS + 11, "q": [0.001 * k, -0.002 * k]}
            w.add_message(cid, k * TICK_NS, json.dumps(msg).encode(), k * TICK_NS)
        w.finish()


def test_replay_of_a_foreign_recording(systems, tmp_path, capsys):
    p = tmp_path / "robot.mcap"
    _foreign_recording(p)
    ctl = make_controller(
        "energy", systems["furuta"].analytic(), default_hardware(systems["furuta"]), "furuta"
    )
    res = replay(p, ctl, tmp_path / "out.mcap", any_schema=True)
    assert res.n_samples == 300 and res.missing_in_recording == 300  # it has no /command to compare
    assert len(read_mcap(tmp_path / "out.mcap").topic("/command")) == 300
    rc = delan(["hil", "replay", "--in", str(p), "--controller", "energy", "--system", "furuta"])
    assert rc == 2 and "McapSchemaError" in capsys.readouterr().err
