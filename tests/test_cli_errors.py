"""Bad input and faults through the `delan` CLI (issue 14): one line, the right exit code, nothing lost.

Each numbered item of the issue has its tests here (robot files: tests/test_robot_files_cli.py; salvage
and the MCAP metadata index: tests/test_hil_mcap.py; the fuzz over every sub-command:
tests/test_cli_fuzz.py).
"""

from __future__ import annotations

import json
import resource
import sys
import textwrap

import numpy as np
import pytest
from cli_helpers import (
    assert_one_line_error,
    run_cli,
    save_uniform_set,
    snapshot,
    train_tiny_checkpoint,
    write_recording,
)

from hil_emulator.mcap_io import read_mcap
from sim.errors import DelanError
from sim.outputs import RunLock

SHORT_S = 0.1  # s: a short furuta recording (50 ticks, the closed-form plant)
SLOW_MODEL_S = 0.003  # s per model call: longer than the 2 ms deadline
SENTINEL = b"an earlier recording that must survive"
FILE_LIMIT_BYTES = 2048  # RLIMIT_FSIZE of the failed-save tests: a checkpoint or data set is larger
RECORDING_LIMIT_BYTES = 60_000  # RLIMIT_FSIZE of the full-disk recording: a few chunks of 1 s
HUGE_DATA_SCALE = 1e200  # "data with values x1e200"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A small pendulum2 data set and a 1-epoch FF-NN checkpoint trained on it."""
    d = tmp_path_factory.mktemp("tiny")
    data = save_uniform_set(d / "p2.npz")
    return {"data": data, "ckpt": train_tiny_checkpoint(data, d / "model.ckpt")}


def _record_args(out, *extra):
    return ["hil", "record", "--system", "furuta", "--controller", "energy", "--out", out, *extra]


# ---------------------------------------------------------------------------------------------- 1


@pytest.mark.parametrize(
    "bad",
    [
        ["--duration", "nan"],
        ["--duration", "inf"],
        ["--duration", "-1"],
        ["--substeps", "0"],
        ["--seed", "-1"],
    ],
    ids=lambda a: " ".join(a),
)
def test_failed_record_leaves_the_existing_recording_untouched(tmp_path, capsys, bad):
    keep = tmp_path / "keep.mcap"
    keep.write_bytes(SENTINEL)
    res = run_cli(capsys, *_record_args(keep, *bad))
    assert_one_line_error(res, bad[0])
    assert snapshot(tmp_path) == {"keep.mcap": SENTINEL}


FAILING_FACTORY = """
FAST_PATHS = ("terms_at", "terms_batch", "inverse_at")
from sim.errors import NonFiniteError


class FailingModel:
    '''The closed-form model until call {after}, then a NaN error (a model that diverges mid-run).'''

    def __init__(self, system):
        self.inner, self.calls = system.analytic(), 0
        self.n_dof = self.inner.n_dof

    def __getattr__(self, name):  # the protocol's methods; not the closed form's own fast paths, which
        if name in FAST_PATHS:  # would evaluate it without this wrapper's inverse
            raise AttributeError(name)
        return getattr(self.inner, name)

    def inverse(self, q, qd, qdd):
        self.calls += 1
        if self.calls > {after}:
            raise NonFiniteError("model output is NaN")
        return self.inner.inverse(q, qd, qdd)


def make(system):
    return FailingModel(system)
"""


def _factory(tmp_path, monkeypatch, name: str, text: str) -> str:
    (tmp_path / f"{name}.py").write_text(textwrap.dedent(text))
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop(name, None)
    return f"{name}:make"


def test_a_run_that_fails_midway_keeps_the_old_file_and_its_partial_recording(tmp_path, capsys, monkeypatch):
    model = _factory(tmp_path, monkeypatch, "failing_model", FAILING_FACTORY.format(after=120))
    out = tmp_path / "r.mcap"
    out.write_bytes(SENTINEL)
    res = run_cli(capsys, *_record_args(out, "--duration", "1", "--model", model, "--deadline-policy", "log"))
    assert_one_line_error(res, "NonFiniteError", "r.mcap.tmp")
    assert out.read_bytes() == SENTINEL
    partial = read_mcap(tmp_path / "r.mcap.tmp")  # finished under its temporary name, readable
    assert partial.metadata["run"]["system"] == "furuta" and partial.topic("/sensors")


class _FileSizeLimit:
    """RLIMIT_FSIZE for the block: a write past ``nbytes`` fails with EFBIG, as on a full disk (Python
    ignores SIGXFSZ)."""

    def __init__(self, nbytes: int):
        self.nbytes = nbytes

    def __enter__(self):
        self.old = resource.getrlimit(resource.RLIMIT_FSIZE)
        resource.setrlimit(resource.RLIMIT_FSIZE, (self.nbytes, self.old[1]))

    def __exit__(self, *exc):
        resource.setrlimit(resource.RLIMIT_FSIZE, self.old)


def test_a_full_disk_during_a_recording_keeps_the_old_file_and_the_partial_one(tmp_path, capsys):
    out = tmp_path / "r.mcap"
    out.write_bytes(SENTINEL)
    with _FileSizeLimit(RECORDING_LIMIT_BYTES):
        res = run_cli(capsys, *_record_args(out, "--duration", "1", "--deadline-policy", "log"))
    line = assert_one_line_error(res, "OutputError", "r.mcap.tmp")
    assert line.count("r.mcap.tmp") == 1 and out.read_bytes() == SENTINEL
    assert read_mcap(tmp_path / "r.mcap.tmp", allow_truncated=True).topic("/sensors")  # salvageable


def test_a_full_disk_during_data_generate_leaves_nothing(tmp_path, capsys):
    with _FileSizeLimit(FILE_LIMIT_BYTES):
        res = run_cli(capsys, "data", "generate", "pendulum2", "uniform", "--samples", "500",
                      "--out", tmp_path / "d.npz")  # fmt: skip
    assert_one_line_error(res, "OutputError", "d.npz")
    assert snapshot(tmp_path) == {}


# ---------------------------------------------------------------------------------------------- 3


@pytest.mark.parametrize("where", ["existing-file", "proc"])
def test_train_checks_out_before_training(tmp_path, capsys, tiny, where):
    out = tmp_path / "a-file" if where == "existing-file" else "/proc/delan-run"
    if where == "existing-file":
        out.write_bytes(SENTINEL)
    res = run_cli(capsys, "train", "--model", "ffnn", "--data", tiny["data"], "--out", out, "--no-progress")
    line = assert_one_line_error(res, "OutputError", "--out")
    assert "model.ckpt" not in line  # the check before training, not a failed save after it


def test_a_failed_final_save_is_one_line_and_leaves_no_partial_checkpoint(tmp_path, capsys, tiny):
    args = ["train", "--model", "ffnn", "--data", tiny["data"], "--epochs", "1", "--width", "64"]
    with _FileSizeLimit(FILE_LIMIT_BYTES):  # like a full disk
        res = run_cli(capsys, *args, "--out", tmp_path / "run", "--no-progress")
    assert_one_line_error(res, "OutputError", "model.ckpt")
    assert not (tmp_path / "run").exists() or snapshot(tmp_path / "run") == {}


# ---------------------------------------------------------------------------------------------- 4


def _train(capsys, data, out, *extra):
    return run_cli(capsys, "train", "--model", "ffnn", "--data", data, "--epochs", "1", "--width", "8",
                   "--out", out, "--no-progress", *extra)  # fmt: skip


def test_train_refuses_an_existing_run_without_resume_or_overwrite(tmp_path, capsys, tiny):
    run = tmp_path / "run"
    assert _train(capsys, tiny["data"], run).rc == 0
    before = snapshot(run)
    assert_one_line_error(_train(capsys, tiny["data"], run), "RunExistsError", "--resume", "--overwrite")
    assert snapshot(run) == before


def test_train_overwrite_replaces_the_run(tmp_path, capsys, tiny):
    run = tmp_path / "run"
    assert _train(capsys, tiny["data"], run).rc == 0
    (run / "model.ckpt").write_bytes(b"old")
    assert _train(capsys, tiny["data"], run, "--overwrite").rc == 0
    assert (run / "model.ckpt").read_bytes() != b"old"


def test_a_second_writer_of_a_run_folder_is_refused(tmp_path, capsys, tiny):
    run = tmp_path / "run"
    run.mkdir()
    with RunLock(run):  # another delan process training into the same folder
        res = _train(capsys, tiny["data"], run)
    assert_one_line_error(res, "RunLockedError", "in use")
    assert snapshot(run) == {}


def test_resume_without_a_checkpoint_is_refused(tmp_path, capsys, tiny):
    assert_one_line_error(_train(capsys, tiny["data"], tmp_path / "run", "--resume"), "--resume")


def test_resume_with_another_width_is_refused(tmp_path, capsys, tiny):
    run = tmp_path / "run"
    assert _train(capsys, tiny["data"], run).rc == 0
    res = _train(capsys, tiny["data"], run, "--resume", "--width", "16")
    assert_one_line_error(res, "CheckpointMismatchError", "width=8")


@pytest.mark.parametrize("experiment", ["energy-control", "inverse-dynamics-control"])
def test_reproduce_refuses_an_existing_run(tmp_path, capsys, experiment):
    (tmp_path / "metrics.json").write_text("{}")
    res = run_cli(capsys, "reproduce", experiment, "--quick", "--out", tmp_path)
    line = assert_one_line_error(res, "RunExistsError", "--overwrite")
    assert "--resume" not in line  # these experiments have no --resume
    assert snapshot(tmp_path) == {"metrics.json": b"{}"}


def test_reproduce_refuses_a_second_writer(tmp_path, capsys):
    with RunLock(tmp_path):
        res = run_cli(capsys, "reproduce", "energy-control", "--quick", "--out", tmp_path)
    assert_one_line_error(res, "RunLockedError")


# ---------------------------------------------------------------------------------------------- 6


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["data", "generate", "pendulum2", "uniform", "--samples", "0"], "--samples"),
        (["data", "generate", "pendulum2", "character", "--samples", "5"], "samples does not apply"),
        (["data", "generate", "pendulum2", "uniform", "--rate", "100"], "character set only"),
        (["data", "generate", "wam4", "uniform-test"], "pendulum2 only"),
        (["data", "generate", "pendulum2", "uniform", "--samples", "10000000"], "--force"),
    ],
    ids=["samples-0", "samples-character", "rate-uniform", "uniform-test-wam4", "samples-limit"],
)
def test_data_generate_coerces_nothing(tmp_path, capsys, args, needle):
    assert_one_line_error(run_cli(capsys, *args, "--out", tmp_path / "d.npz"), needle)
    assert snapshot(tmp_path) == {}


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--seeds", "0"], "--seeds"),
        (["--system", "mars"], "UnknownSystemError"),
        (["--epochs", "0"], "--epochs"),
        (["--seeds", "100000"], "--force"),
    ],
    ids=["seeds-0", "system-mars", "epochs-0", "seeds-limit"],
)
def test_train_coerces_nothing(tmp_path, capsys, tiny, extra, needle):
    res = run_cli(capsys, "train", "--model", "ffnn", "--data", tiny["data"], "--out", tmp_path / "r", *extra)
    assert_one_line_error(res, needle)
    assert snapshot(tmp_path) == {}


@pytest.mark.parametrize(
    ("duration", "needle"), [("1e5", "--force"), ("0.001", "--duration")], ids=["too-long", "no-tick"]
)
def test_record_duration_is_bounded(tmp_path, capsys, duration, needle):
    assert_one_line_error(run_cli(capsys, *_record_args(tmp_path / "r.mcap", "--duration", duration)), needle)
    assert snapshot(tmp_path) == {}


# ---------------------------------------------------------------------------------------------- 7


@pytest.mark.parametrize("sidecar", ["[1, 2]", "null", '"text"', "{}"])
def test_data_info_on_a_sidecar_that_is_not_an_object(tmp_path, capsys, tiny, sidecar):
    data = tmp_path / "d.npz"
    data.write_bytes(tiny["data"].read_bytes())
    data.with_suffix(".json").write_text(sidecar)
    assert_one_line_error(run_cli(capsys, "data", "info", data), "DatasetError", "d.json")


@pytest.mark.parametrize(
    ("extra", "needle"),
    [(["--seed", "-1"], "--seed"), (["--rate", "0"], "--rate"), (["--rate", "-500"], "--rate")],
    ids=["seed", "rate-0", "rate-negative"],
)
def test_data_generate_bad_numbers(tmp_path, capsys, extra, needle):
    res = run_cli(capsys, "data", "generate", "pendulum2", "character", "--out", tmp_path / "c.npz", *extra)
    assert_one_line_error(res, needle)


UNWRITABLE_OUTS = ["/proc/delan/x", "/sys/delan-x", "/dev/full"]


@pytest.mark.parametrize("out", UNWRITABLE_OUTS)
@pytest.mark.parametrize("command", ["generate", "evaluate", "rollout"])
def test_unwritable_out_is_one_line(capsys, tiny, out, command):
    suffix = ".json" if command == "evaluate" else ".npz"
    target = out if out == "/dev/full" else out + suffix
    args = {
        "generate": ["data", "generate", "pendulum2", "uniform", "--samples", "10"],
        "evaluate": ["evaluate", tiny["ckpt"], "--data", tiny["data"]],
        "rollout": ["rollout", tiny["ckpt"]],
    }[command]
    assert_one_line_error(run_cli(capsys, *args, "--out", target), "OutputError", target)


@pytest.mark.parametrize(
    ("extra", "needle"),
    [(["--lr", "nan"], "lr"), (["--lr", "-1"], "lr"), (["--activation", "bogus"], "activation")],
    ids=["lr-nan", "lr-negative", "activation"],
)
def test_train_bad_hyper_parameters(tmp_path, capsys, tiny, extra, needle):
    res = run_cli(capsys, "train", "--model", "ffnn", "--data", tiny["data"], "--out", tmp_path / "r", *extra)
    assert_one_line_error(res, "ConfigError", needle)


def test_train_on_absurdly_large_values(tmp_path, capsys):
    data = save_uniform_set(tmp_path / "huge.npz", scale=HUGE_DATA_SCALE)
    res = run_cli(capsys, "train", "--model", "ffnn", "--data", data, "--out", tmp_path / "r")
    assert_one_line_error(res, "DatasetError", "'tau'", "1e+12")
    assert not (tmp_path / "r").exists()


def test_evaluate_on_data_of_another_system(tmp_path, capsys, tiny):
    wam = save_uniform_set(tmp_path / "wam.npz", system="wam4", samples=16)
    res = run_cli(capsys, "evaluate", tiny["ckpt"], "--data", wam, "--out", tmp_path / "m.json")
    assert_one_line_error(res, "DatasetMismatchError", "2-DoF", "4 DoF")
    assert not (tmp_path / "m.json").exists()


def test_rollout_of_a_checkpoint_of_another_2dof_system(tmp_path, capsys):
    data = save_uniform_set(tmp_path / "cp.npz", system="cartpole")
    ckpt = train_tiny_checkpoint(data, tmp_path / "c.ckpt")
    res = run_cli(capsys, "rollout", ckpt, "--out", tmp_path / "r.npz")
    assert_one_line_error(res, "DatasetMismatchError", "cartpole")
    assert not (tmp_path / "r.npz").exists()


def test_rollout_substeps_zero(capsys, tiny):
    assert_one_line_error(run_cli(capsys, "rollout", tiny["ckpt"], "--substeps", "0"), "--substeps")


INTERRUPTING_FACTORY = """
FAST_PATHS = ("terms_at", "terms_batch", "inverse_at")
class InterruptedModel:
    '''The closed-form model; the user presses Ctrl-C at call {after} (Python's SIGINT handler raises
    KeyboardInterrupt in the main thread: raised here directly, as a test worker may ignore SIGINT).'''

    def __init__(self, system):
        self.inner, self.calls = system.analytic(), 0
        self.n_dof = self.inner.n_dof

    def __getattr__(self, name):  # the protocol's methods; not the closed form's own fast paths, which
        if name in FAST_PATHS:  # would evaluate it without this wrapper's inverse
            raise AttributeError(name)
        return getattr(self.inner, name)

    def inverse(self, q, qd, qdd):
        self.calls += 1
        if self.calls == {after}:
            raise KeyboardInterrupt
        return self.inner.inverse(q, qd, qdd)


def make(system):
    return InterruptedModel(system)
"""


def test_sigint_of_record_finishes_the_file_and_exits_130(tmp_path, capsys, monkeypatch):
    model = _factory(tmp_path, monkeypatch, "interrupted_model", INTERRUPTING_FACTORY.format(after=60))
    out = tmp_path / "r.mcap"
    res = run_cli(capsys, *_record_args(out, "--duration", "2", "--model", model, "--deadline-policy", "log"))
    assert_one_line_error(res, "InterruptedRunError", str(out), rc=130)
    log = read_mcap(out)  # finished: every CRC and the footer hold
    assert log.finished and log.metadata["result"] == {"interrupted": "true"}
    assert 0 < len(log.topic("/sensors")) < 1000
    assert not (tmp_path / "r.mcap.tmp").exists()


def test_debug_shows_the_traceback(tmp_path):
    from experiments.cli import main

    with pytest.raises(DelanError, match="--duration"):
        main([*_record_args(str(tmp_path / "r.mcap"), "--duration", "nan"), "--debug"])


def test_argument_parse_errors_are_one_line(capsys):
    assert_one_line_error(
        run_cli(capsys, "data", "generate", "pendulum2", "uniform", "--samples", "x"), "--samples"
    )


# ---------------------------------------------------------------------------------------------- 8


SLOW_FACTORY = """
FAST_PATHS = ("terms_at", "terms_batch", "inverse_at")
import time


class SlowModel:
    '''The closed-form model behind a {delay} s pause per call (a learned model too slow for 2 ms).'''

    def __init__(self, system):
        self.inner = system.analytic()
        self.n_dof = self.inner.n_dof

    def __getattr__(self, name):  # the protocol's methods; not the closed form's own fast paths, which
        if name in FAST_PATHS:  # would evaluate it without this wrapper's inverse
            raise AttributeError(name)
        return getattr(self.inner, name)

    def inverse(self, q, qd, qdd):
        time.sleep({delay})
        return self.inner.inverse(q, qd, qdd)


def make(system):
    return SlowModel(system)
"""


def test_a_controller_that_misses_its_deadlines_fails_the_run(tmp_path, capsys, monkeypatch):
    model = _factory(tmp_path, monkeypatch, "slow_model", SLOW_FACTORY.format(delay=SLOW_MODEL_S))
    out = tmp_path / "r.mcap"
    res = run_cli(capsys, *_record_args(out, "--duration", str(SHORT_S), "--model", model, "--clock", "wall"))
    assert_one_line_error(res, "DeadlineHealthError", "--max-miss-fraction", str(out), rc=1)
    summary = json.loads(res.out.splitlines()[-1])
    assert summary["deadline_misses"] == summary["controller_calls"] > 0
    assert summary["deadline_check"] == {"max_miss_fraction": 0.05, "passed": False}
    assert read_mcap(out).metadata["result"]["deadline_misses"] == str(summary["deadline_misses"])


def test_the_deadline_threshold_is_configurable(tmp_path, capsys, monkeypatch):
    model = _factory(tmp_path, monkeypatch, "slow_model", SLOW_FACTORY.format(delay=SLOW_MODEL_S))
    out = tmp_path / "r.mcap"
    res = run_cli(capsys, *_record_args(out, "--duration", str(SHORT_S), "--model", model, "--clock", "wall",
                                        "--max-miss-fraction", "1"))  # fmt: skip
    assert res.rc == 0, res.err_lines
    assert json.loads(res.out.splitlines()[-1])["deadline_check"]["passed"]


def test_replay_checks_deadlines_when_asked(tmp_path, capsys, monkeypatch):
    model = _factory(tmp_path, monkeypatch, "slow_model", SLOW_FACTORY.format(delay=SLOW_MODEL_S))
    rec = write_recording(tmp_path / "rec.mcap")
    args = ["hil", "replay", "--in", rec, "--controller", "energy", "--model", model, "--clock", "wall"]
    assert run_cli(capsys, *args).rc == 0  # a replay only compares commands by default
    assert_one_line_error(run_cli(capsys, *args, "--max-miss-fraction", "0.5"), "DeadlineHealthError", rc=1)


def test_record_summary_states_deadline_health(tmp_path, capsys):
    res = run_cli(capsys, *_record_args(tmp_path / "r.mcap", "--duration", str(SHORT_S),
                                        "--deadline-policy", "log"))  # fmt: skip
    assert res.rc == 0, res.err_lines
    s = json.loads(res.out.splitlines()[-1])
    assert s["controller_calls"] == 50 and 0 <= s["deadline_misses"] <= 50
    assert s["deadline_check"] == {"max_miss_fraction": None, "passed": True}  # "log": no check
    assert np.isclose(s["deadline_miss_fraction"], s["deadline_misses"] / 50)
