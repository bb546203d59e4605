"""Task kinds a sweep can run. Each takes ``(cell, task_dir)`` and returns a metrics dict
``{METRIC: {"mean", "std", "per_seed"}}`` for the cell's stacked seeds.

``train-eval``: train ``cell["model"]`` on ``cell["dataset"]`` of ``cell["system"]`` with all of the
cell's seeds stacked (one model, one launch per step), then evaluate it the way the model-prediction
experiment does (τ and component nMSE on the test split, rollouts and VPT on the test trajectories).
``cell["fixed"]`` may set ``epochs``, ``uniform_samples``, ``uniform_test_samples``, ``lr``,
``batch_size``; ``cell["hparams"]`` any :class:`learners.training.TrainConfig` field.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from experiments.sweep import SweepConfigError

_PRESET_KEYS = ("uniform_samples", "uniform_test_samples", "substeps_character", "substeps_uniform")


@functools.lru_cache(maxsize=4)
def _data(system_name: str, preset_items: tuple):
    """Training/test data and the truth rollout per data set, cached per worker process."""
    import sim
    from experiments.model_prediction import Preset, load_data, truth_rollout

    preset = Preset("sweep", **dict(preset_items))
    system = sim.load_system(system_name, damping=False)
    truth = system.analytic()
    data = load_data(system, preset)
    return truth, data, {name: truth_rollout(truth, d) for name, d in data.items()}


def train_eval(cell: dict, task_dir: Path) -> dict:
    import torch

    from experiments.model_prediction import evaluate_model, quick_preset
    from learners.metrics import summarize
    from learners.training import Trainer, make_config

    torch.set_num_threads(1)  # one core per task: the engine supplies the parallelism
    if cell["system"] != "pendulum2":
        raise SweepConfigError(f"train-eval supports the pendulum2 data sets, not {cell['system']!r}")
    fixed = dict(cell.get("fixed", {}))
    preset = quick_preset(len(cell["seeds"]))
    preset = replace(preset, **{k: fixed.pop(k) for k in _PRESET_KEYS if k in fixed})
    truth, data, truth_rolls = _data(cell["system"], tuple((k, getattr(preset, k)) for k in _PRESET_KEYS))
    if cell["dataset"] not in data:
        raise SweepConfigError(f"unknown data set {cell['dataset']!r}; known: {', '.join(data)}")
    d = data[cell["dataset"]]
    epochs = fixed.pop("epochs", preset.epochs[cell["dataset"]].get(cell["model"], 100))
    settings = {
        "lr": preset.lr,
        "lr_schedule": preset.lr_schedule,
        "lr_min": preset.lr_min,
        "batch_size": preset.batch_size,
        **fixed,
        **cell.get("hparams", {}),
    }
    cfg = make_config(
        cell["system"],
        model=cell["model"],
        seeds=list(cell["seeds"]),
        epochs=epochs,
        continuous=[True, True],
        val_every=0,
        progress=False,
        **settings,
    )
    trainer = Trainer(cfg, d["train"], checkpoint_path=task_dir / "model.ckpt")
    trainer.run()
    res, _ = evaluate_model(trainer.model, truth, d, truth_rolls[cell["dataset"]])
    return {k: summarize(v) for k, v in res.items()}


TASKS: dict[str, Callable[[dict, Path], dict]] = {"train-eval": train_eval}

# relative cost of one training sample per model at equal width (measured on the character set)
_MODEL_COST = {"delan-blackbox": 6.0, "delan-structured": 1.0, "hnn-blackbox": 0.8, "hnn-structured": 0.6}


def estimate_cost(cell: dict) -> float:
    """A rough relative cost of a task (for longest-first scheduling): epochs x seeds x width^2 x the
    model's per-sample cost; 1.0 for what it cannot judge."""
    if cell.get("task") != "train-eval":
        return 1.0
    merged = {**cell.get("fixed", {}), **cell.get("hparams", {})}
    width = float(merged.get("width", 64))
    epochs = float(merged.get("epochs", 100)) + float(merged.get("refine_iters", 0))
    return epochs * len(cell.get("seeds", [0])) * width**2 * _MODEL_COST.get(cell.get("model"), 0.15)


def resolve_task(name: str) -> Callable[[dict, Path], dict]:
    if name not in TASKS:
        raise SweepConfigError(f"unknown task kind {name!r}; known: {', '.join(TASKS)}")
    return TASKS[name]
