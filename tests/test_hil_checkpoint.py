"""`delan hil record|replay --model PATH.ckpt [--seed-index K]`: a trained checkpoint in the loop."""

from __future__ import annotations

import json

import pytest

from hil_emulator.mcap_io import read_mcap
from tests.cli_helpers import assert_one_line_error, run_cli, save_uniform_set

SEEDS = 2  # seeds of the tiny checkpoint
RECORD_S = 0.2  # s per recording


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A 1-epoch structured DeLaN of pendulum2 with two seeds (``delan train``'s checkpoint format)."""
    from learners.training import Trainer, make_config
    from sim.datasets import load_dataset

    folder = tmp_path_factory.mktemp("ckpt")
    ds = load_dataset(save_uniform_set(folder / "u.npz", "pendulum2"))
    cfg = make_config(
        "pendulum2",
        model="delan-structured",
        seeds=SEEDS,
        epochs=1,
        width=8,
        depth=1,
        batch_size=32,
        progress=False,
        val_every=0,
    )
    Trainer(cfg, ds.arrays, checkpoint_path=folder / "model.ckpt").run()
    return folder / "model.ckpt"


def _record(capsys, out, *extra):
    return run_cli(
        capsys,
        "hil",
        "record",
        "--system",
        "pendulum2",
        "--controller",
        "id",
        "--duration",
        RECORD_S,
        "--out",
        out,
        *extra,
    )


def _commands(path) -> list:
    return [m.payload["u"] for m in read_mcap(path).topic("/command")]


def test_record_runs_the_checkpoint_seed_and_names_it(checkpoint, tmp_path, capsys):
    res = _record(capsys, tmp_path / "s1.mcap", "--model", checkpoint, "--seed-index", 1)
    assert res.rc == 0, res.err_lines
    assert json.loads(res.out.strip().splitlines()[-1])["stop_reason"] is None
    run = read_mcap(tmp_path / "s1.mcap", topics=()).metadata["run"]
    assert run["model"] == str(checkpoint) and run["model_kind"] == "delan-structured"
    assert run["model_seed_index"] == "1" and run["model_seed"] == "1"


def test_seeds_of_a_checkpoint_are_different_models(checkpoint, tmp_path, capsys):
    for k in range(SEEDS):
        assert _record(capsys, tmp_path / f"s{k}.mcap", "--model", checkpoint, "--seed-index", k).rc == 0
    assert _commands(tmp_path / "s0.mcap") != _commands(tmp_path / "s1.mcap")


def test_a_run_folder_names_its_checkpoint(checkpoint, tmp_path, capsys):
    assert _record(capsys, tmp_path / "f.mcap", "--model", checkpoint.parent).rc == 0
    assert read_mcap(tmp_path / "f.mcap", topics=()).metadata["run"]["model_seed_index"] == "0"


def test_replay_with_the_same_checkpoint_seed_is_bit_exact(checkpoint, tmp_path, capsys):
    rec = tmp_path / "r.mcap"
    assert _record(capsys, rec, "--model", checkpoint, "--seed-index", 1).rc == 0
    args = ("hil", "replay", "--in", rec, "--controller", "id", "--model", checkpoint, "--require-identical")
    assert run_cli(capsys, *args, "--seed-index", 1).rc == 0
    assert run_cli(capsys, *args, "--seed-index", 0).rc == 1  # the other seed's commands differ


def test_checkpoint_of_another_system_is_a_one_line_error(checkpoint, tmp_path, capsys):
    out = tmp_path / "x.mcap"
    res = run_cli(
        capsys,
        "hil",
        "record",
        "--system",
        "furuta",
        "--controller",
        "energy",
        "--model",
        checkpoint,
        "--out",
        out,
    )
    assert_one_line_error(res, "ModelMismatchError", "pendulum2", "furuta")
    assert not out.exists()


@pytest.mark.parametrize(
    ("model", "seed_index", "needle"),
    [("ckpt", 2, "indices 0..1"), ("analytic", 0, "seed index"), ("missing.ckpt", None, "does not exist")],
)
def test_bad_model_arguments_are_one_line_errors(checkpoint, tmp_path, capsys, model, seed_index, needle):
    spec = {"ckpt": checkpoint, "missing.ckpt": tmp_path / "missing.ckpt"}.get(model, model)
    extra = () if seed_index is None else ("--seed-index", seed_index)
    res = _record(capsys, tmp_path / "x.mcap", "--model", spec, *extra)
    assert_one_line_error(res, needle)
    assert not (tmp_path / "x.mcap").exists()
