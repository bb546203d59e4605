"""User-facing errors of the HIL emulator. All derive from :class:`sim.errors.DelanError`.

MCAP read errors carry the byte ``offset`` (file offset of the offending record, or where the file
ends) and the ``topic`` where it is known, and name both in their message.
"""

from __future__ import annotations

from sim.errors import DelanError, NonFiniteError

try:  # the learners' class, so that catching either one catches both
    from learners.errors import EnergyNotAvailableError as _LearnersEnergyNotAvailable
except ImportError:  # pragma: no cover - learners is optional for the emulator
    _LearnersEnergyNotAvailable = NotImplementedError


class HilError(DelanError):
    """Base class of the HIL emulator's errors."""


class HilConfigError(HilError, ValueError):
    """An impossible emulator/controller configuration (unknown name, wrong system, bad gain shape)."""


class DeadlineHealthError(HilError):
    """A run whose controller missed more deadlines than the allowed fraction (exit code 1: the run
    happened and its recording is kept, but its result cannot be trusted)."""

    exit_code = 1


class ModelMismatchError(HilConfigError):
    """A controller model for another robot: a checkpoint of another system or number of joints, or a
    seed index the checkpoint does not have."""


class EnergyNotAvailableError(HilError, _LearnersEnergyNotAvailable):
    """The controller needs E(q, qd) but the model cannot provide it (e.g. the FF-NN)."""


class McapReadError(HilError):
    """An MCAP file that cannot be read as recorded data.

    Attributes: ``path`` (str or None), ``offset`` (byte offset or None), ``topic`` (str or None).
    """

    def __init__(
        self, problem: str, *, offset: int | None = None, topic: str | None = None, path: str | None = None
    ):
        self.problem = problem
        self.offset = offset
        self.topic = topic
        self.path = path
        where = []
        if path is not None:
            where.append(str(path))
        if offset is not None:
            where.append(f"byte offset {offset}")
        if topic is not None:
            where.append(f"topic {topic}")
        super().__init__(f"{problem}" + (f" ({', '.join(where)})" if where else ""))


class McapTruncatedError(McapReadError):
    """The file ends inside a record, or before the footer (e.g. the recorder was killed)."""


class McapCorruptError(McapReadError):
    """A record cannot be parsed, has inconsistent fields, or the file magic is wrong."""


class McapCRCError(McapCorruptError):
    """A chunk, data-section or summary CRC does not match the bytes on disk."""


class McapSchemaError(McapReadError):
    """A channel's schema is missing or is not the expected one, or a payload violates it."""


class McapTimeOrderError(McapReadError):
    """Log times on a topic go backwards."""


class McapNonFiniteError(McapReadError, NonFiniteError):
    """A payload holds NaN or infinity."""
