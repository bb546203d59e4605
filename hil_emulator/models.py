"""The controller's model from its name: the closed form, Newton, a trained checkpoint or a factory.

``--model`` of ``delan hil record|replay``: ``analytic`` (the closed-form model; the float64
rigid-body model of :mod:`sim.rigid_body` where there is none: wam4, robot files), ``rigid`` (the
rigid-body model), ``newton`` (the Newton system), ``PATH.ckpt`` (a checkpoint that
``delan train`` or ``delan reproduce`` wrote, or a run folder holding ``model.ckpt``: seed
``seed_index`` of its stacked model as a :class:`sim.protocol.DynamicsModel` view,
``StackedModel.dynamics(k)``, the model's own fastest path -- the Warp control call for the
structured models), or ``module:factory`` (``factory(system) -> DynamicsModel``). Loading a
checkpoint imports torch (learners); nothing else here does.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path

from hil_emulator.errors import HilConfigError, ModelMismatchError
from sim.rigid_body import rigid_body_model

MODEL_SPECS = "analytic, rigid, newton, PATH.ckpt (or a run folder with model.ckpt), or module:factory"
CHECKPOINT_NAME = "model.ckpt"  # the checkpoint in a `delan train` run folder


def checkpoint_path(spec: str) -> Path | None:
    """The checkpoint ``spec`` names (a ``.ckpt`` path, or a folder holding ``model.ckpt``), or None
    when ``spec`` is not a checkpoint."""
    p = Path(spec)
    if spec.endswith(".ckpt"):
        return p
    if p.is_dir() and (p / CHECKPOINT_NAME).is_file():
        return p / CHECKPOINT_NAME
    return None


def checkpoint_seeds(spec: str) -> int:
    """The number of stacked seeds of the checkpoint ``spec`` names (HilConfigError if it names none;
    the learners' CheckpointError for an unreadable file)."""
    ckpt = checkpoint_path(spec)
    if ckpt is None:
        raise HilConfigError(f"the seeds of a model are a checkpoint's, and {spec!r} is none")
    from learners.training import load_trained  # torch: only for a checkpoint

    stacked, _ = load_trained(ckpt)
    return int(stacked.S)


def load_model(
    spec: str, system, seed_index: int | None = None, ensemble: bool = False
) -> tuple[object, dict[str, str]]:
    """The controller's DynamicsModel for ``spec`` (module docstring) on ``system`` (a
    :class:`sim.newton_system.NewtonSystem`), and the run-metadata entries that describe it.

    ``seed_index`` (checkpoints only; default 0) picks the seed of a stacked checkpoint;
    ``ensemble`` (checkpoints of two or more seeds) takes all of them instead, as the mean of the
    seeds with their spread (:class:`learners.ensemble.EnsembleDynamics`). Raises
    HilConfigError for an unknown spec or a seed index without a checkpoint, ModelMismatchError for a
    checkpoint of another system, other number of joints or without that seed, and the learners'
    CheckpointError for a missing or corrupt checkpoint file.
    """
    ckpt = checkpoint_path(spec)
    if seed_index is not None and ckpt is None:
        raise HilConfigError(f"a seed index selects a seed of a checkpoint model, and {spec!r} is none")
    if ensemble and (ckpt is None or seed_index is not None):
        raise HilConfigError(
            "an ensemble is the seeds of a checkpoint model: give a checkpoint --model and no seed index"
        )
    if ckpt is not None:
        return _checkpoint_model(ckpt, system, 0 if seed_index is None else seed_index, ensemble)
    meta = {"model": spec}
    if spec == "analytic":
        return system.analytic() or rigid_body_model(system), meta
    if spec == "rigid":
        return rigid_body_model(system), meta
    if spec == "newton":
        return system, meta
    if ":" in spec:
        mod, _, attr = spec.partition(":")
        try:
            factory = getattr(importlib.import_module(mod), attr)
        except (ImportError, AttributeError) as exc:
            raise HilConfigError(f"cannot load model factory {spec!r} ({exc})") from None
        return factory(system), meta
    raise HilConfigError(f"unknown model {spec!r} ({MODEL_SPECS})")


def resolve_model(spec: str, system, seed_index: int | None = None):
    """The controller's DynamicsModel for ``spec`` (:func:`load_model` without the metadata)."""
    return load_model(spec, system, seed_index)[0]


def _checkpoint_model(
    path: Path, system, seed_index: int, ensemble: bool = False
) -> tuple[object, dict[str, str]]:
    from learners.training import load_trained  # torch: only for a checkpoint

    stacked, ck = load_trained(path)
    cfg = ck["config"]
    kind, name, n = cfg.get("model", "?"), cfg.get("system"), int(ck.get("n_dof", -1))
    if name != system.name or n != system.n_dof:
        raise ModelMismatchError(
            f"checkpoint {path} holds a {kind} model of {name} ({n} DoF), not of {system.name} "
            f"({system.n_dof} DoF)"
        )
    seeds = list(cfg.get("seeds", range(stacked.S)))
    if not 0 <= seed_index < stacked.S:
        raise ModelMismatchError(
            f"checkpoint {path} holds {stacked.S} seed(s) (indices 0..{stacked.S - 1}), not seed index "
            f"{seed_index}"
        )
    meta = {
        "model": str(path),
        "model_kind": str(kind),
        "model_seed_index": str(seed_index),
        "model_seed": str(seeds[seed_index]) if seed_index < len(seeds) else "?",
        "model_epochs": str(ck.get("epoch", "?")),
    }
    if ensemble:
        from learners.ensemble import EnsembleDynamics

        if stacked.S < 2:
            raise ModelMismatchError(f"checkpoint {path} holds {stacked.S} seed: an ensemble needs 2 or more")
        meta.update(model_seed_index="all", model_seed=json.dumps(seeds), model_ensemble=str(stacked.S))
        return EnsembleDynamics(stacked), meta
    return stacked.dynamics(seed_index), meta
