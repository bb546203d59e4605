"""Exceptions of the harness. Every error a user can cause derives from :class:`DelanError`."""

from __future__ import annotations


class DelanError(Exception):
    """Base class: a problem with the user's input or environment, reported as one line by the CLI."""


class UnknownSystemError(DelanError, KeyError):
    """A system name that is not registered (the message lists the known ones)."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class RobotFileError(DelanError):
    """A URDF/MJCF file that is missing or cannot be parsed."""


class ShapeError(DelanError, ValueError):
    """An array with the wrong shape for the system (message names the argument and expected shape)."""


class NonFiniteError(DelanError, ValueError):
    """NaN or inf where finite values are required (message names the array and first bad index)."""


class DatasetError(DelanError):
    """A data set file or its JSON sidecar is missing, malformed, or inconsistent."""


class DivergenceError(DelanError, FloatingPointError):
    """A simulation or model rollout produced non-finite values (message names the step)."""
