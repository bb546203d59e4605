"""Exceptions of the harness. Every error a user can cause derives from :class:`DelanError`.

The CLI prints a :class:`DelanError` as one line on stderr and exits with its ``exit_code`` (2: bad
input or environment; a few result-level failures use another code, see the subclasses).
"""

from __future__ import annotations


class DelanError(Exception):
    """Base class: a problem with the user's input or environment, reported as one line by the CLI."""

    exit_code = 2


class ArgumentError(DelanError, ValueError):
    """An argument out of its range, non-finite, or of the wrong kind (names the argument and the range)."""


class LimitExceededError(ArgumentError):
    """A size past its stated upper bound (the message names the bound; the CLI's ``--force`` passes it)."""


class UnknownSystemError(DelanError, KeyError):
    """A system name that is not registered (the message lists the known ones)."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class RobotFileError(DelanError):
    """A URDF/MJCF file that is missing or cannot be parsed."""


class NonPhysicalInertiaError(RobotFileError):
    """A robot file whose inertial data no rigid body can have: a negative or non-finite mass, an
    inertia tensor that is not symmetric positive semi-definite or violates the triangle inequality,
    or links that leave the joint-space mass matrix singular (the message names the link)."""


class UnsupportedJointError(DelanError, ValueError):
    """A robot model the kinematic tree cannot describe (the message names the joint and its type)."""


class ShapeError(DelanError, ValueError):
    """An array with the wrong shape for the system (message names the argument and expected shape)."""


class NonFiniteError(DelanError, ValueError):
    """NaN or inf where finite values are required (message names the array and first bad index)."""


class DatasetError(DelanError):
    """A data set file or its JSON sidecar is missing, malformed, or inconsistent."""


class DivergenceError(DelanError, FloatingPointError):
    """A simulation or model rollout produced non-finite values (message names the step)."""


class OutputError(DelanError):
    """An output that cannot be written: a folder that is not writable, a target that is a directory or
    a device, too little free space, a failed write (the message names the path and the reason)."""


class RunExistsError(OutputError):
    """An output folder that already holds a run (pass ``--resume`` or ``--overwrite``), or a partial
    recording of an earlier run that would be overwritten."""


class RunLockedError(OutputError):
    """Another process is writing the same run folder or output file (it holds the lock)."""


class InterruptedRunError(DelanError):
    """The user interrupted a run (SIGINT); the message says what was kept. Exit code 130."""

    exit_code = 130
