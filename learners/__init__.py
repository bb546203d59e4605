"""Torch models (DeLaN, HNN, FF-NN, system identification), losses, training and metrics.

The names of ``__all__`` are the package's front door: :func:`build_model` (a registry name of
:data:`MODEL_NAMES` -> a :class:`StackedModel` of S seeds), :class:`Trainer` / :class:`TrainConfig` /
:func:`make_config` / :func:`load_trained`, the metrics of the paper and the model classes.
``import learners`` imports only its errors: torch (and, through the structured models, Warp) load
with the first exported name that needs them, each name's module on first access (PEP 562), so the
packages above that need only the errors (``hil_emulator``) stay free of torch.
"""

from __future__ import annotations

import importlib
from typing import Any

from learners.errors import (
    CheckpointError,
    ConfigError,
    DatasetMismatchError,
    EnergyNotAvailableError,
    NonFiniteLossError,
    SingularHessianError,
    UnknownModelError,
    UnsupportedJointError,
)

_LAZY = {  # submodule: the names it exports, imported on first access
    "checkpoint": ("dataset_hash", "load_checkpoint", "save_checkpoint"),
    "losses": ("LOSSES", "compute_loss", "multistep_loss"),
    "metrics": (
        "energy_drift",
        "energy_tracking_error",
        "inverse_metrics",
        "nmse",
        "rollout",
        "summarize",
        "valid_prediction_time",
    ),
    "models.actuation": ("FrictionConfig", "wrap_model"),
    "models.base": ("SeedDynamics", "StackedDynamics", "StackedModel"),
    "models.blackbox": ("BlackBoxHamiltonian", "BlackBoxLagrangian"),
    "models.ffnn": ("FeedForward",),
    "models.structured": ("StructuredHamiltonian", "StructuredLagrangian"),
    "registry": ("MODEL_NAMES", "build_model"),
    "sysid": ("SystemIdentification",),
    "training": ("TrainConfig", "Trainer", "load_trained", "make_config"),
}
_ORIGIN = {name: module for module, names in _LAZY.items() for name in names}

__all__ = [
    "CheckpointError",
    "ConfigError",
    "DatasetMismatchError",
    "EnergyNotAvailableError",
    "NonFiniteLossError",
    "SingularHessianError",
    "UnknownModelError",
    "UnsupportedJointError",
]
__all__ += sorted(_ORIGIN)


def __getattr__(name: str) -> Any:
    if name not in _ORIGIN:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_ORIGIN[name]}"), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
