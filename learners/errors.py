"""User-facing errors of the learners package (all derive from :class:`sim.errors.DelanError`)."""

from __future__ import annotations

from sim.errors import ArgumentError, DatasetError, DelanError
from sim.errors import UnsupportedJointError as UnsupportedJointError  # raised by sim.kinematic_tree


class UnknownModelError(DelanError, KeyError):
    """A model name that is not in the registry (the message lists the known ones)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class ConfigError(ArgumentError):
    """An invalid training configuration (unknown key, bad value or type, unreadable TOML file)."""


class CheckpointError(DelanError):
    """A checkpoint that is missing, truncated, corrupt, or of an unknown format version."""


class DatasetMismatchError(DatasetError):
    """A checkpoint resumed or evaluated on a data set other than the one it was trained on, or on one
    of another system or number of degrees of freedom."""


class CheckpointMismatchError(ConfigError):
    """A ``--resume`` whose configuration differs from the checkpoint's in a field that fixes the
    model's architecture or the run (the message names the fields and both values)."""


class NonFiniteLossError(DelanError, FloatingPointError):
    """A NaN/inf training loss; the message names the epoch and the seed(s) concerned."""

    def __init__(self, message: str, epoch: int, seeds: list[int]):
        super().__init__(message)
        self.epoch = epoch
        self.seeds = seeds


class SingularHessianError(DelanError, FloatingPointError):
    """A black-box Lagrangian whose Hessian d2L/dqd2 is singular or indefinite at some samples.

    ``mask`` is the boolean array of the offending samples (shape of the batch, ``[S, B]`` or ``[B]``).
    """

    def __init__(self, message: str, mask):
        super().__init__(message)
        self.mask = mask


class EnergyNotAvailableError(DelanError, NotImplementedError):
    """The model has no energy (the feed-forward baseline)."""
