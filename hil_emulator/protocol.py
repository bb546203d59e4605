"""The two protocols of the emulator: clocked blocks with declared ports, and controllers.

**Block** (Drake's systems discipline, discrete time). A block declares the names of its input and
output ports (``inputs``, ``outputs``: tuples of str), keeps everything that changes from tick to tick
in one dataclass (``state``: queues, held values, random generators) and is otherwise an immutable
set of parameters. ``reset()`` puts the state back where construction left it (random generators
re-seeded: an episode re-run after ``reset`` is the same episode) and returns the initial values of
the output ports; ``update(tick, inputs) -> outputs`` advances the block by one 2 ms tick, reading
exactly its declared input ports from ``inputs`` (a mapping; extra keys are ignored) and returning a
dict with exactly its declared output ports. Nothing reads another block's private attributes: a
block sees the others only through the port values the tick loop hands it
(:func:`hil_emulator.loop.run_tick` wires them by name).

Port values are numpy arrays (per-joint ports ``[n]`` float64; counts int64), Python ints (time
stamps, ns) and bools. Fleet mode will run the same blocks on a leading episode axis ``E``
(``[E, n]``, ``[E]``): a block's update equation is written on arrays, and an event that may or may
not happen in a tick is a boolean port (``delivered``, ``called``, ``miss``), never a missing value.

**Controller**: ``reset()`` (back to the state before the first sample) and
``step(stamp_ns, q) -> (u, tau_des)`` for one delivered sensor sample (time stamp in ns, measured
positions ``[n]``): the command ``u [m]`` of the actuated joints and the desired generalised force
``tau_des [n]``. A controller is deterministic: the same sample sequence after ``reset`` gives the
same commands, bit for bit (that is what replay checks). A **reporting controller** also has
``report()`` (:class:`ReportingController`): what the last call found (a model uncertainty, a fallback,
events), logged by the loop.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np

from hil_emulator.errors import HilConfigError

Ports = Mapping[str, Any]


@runtime_checkable
class Block(Protocol):
    """A clocked emulator block (module docstring)."""

    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    state: Any

    def reset(self) -> dict[str, Any]: ...

    def update(self, tick: int, inputs: Ports) -> dict[str, Any]: ...


@runtime_checkable
class Controller(Protocol):
    """A controller in the loop (module docstring)."""

    def reset(self) -> None: ...

    def step(self, stamp_ns: int, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@runtime_checkable
class ReportingController(Controller, Protocol):
    """A controller that also reports on each call (e.g. the supervisor of
    :mod:`hil_emulator.supervisor`): ``report()`` gives ``{"uncertainty": float | None, "fallback":
    bool, "events": [(kind, detail)]}``, read by the loop after every ``step``
    (``/controller/uncertainty``, ``/events``)."""

    def report(self) -> dict[str, Any]: ...


def check_block(block: object, role: str) -> Block:
    """``block`` if it follows the :class:`Block` protocol, else HilConfigError naming ``role``."""
    if not isinstance(block, Block):
        raise HilConfigError(
            f"the {role} ({type(block).__name__}) is not an emulator block: it needs inputs, outputs, "
            "state, reset() and update(tick, inputs)"
        )
    return block


def check_controller(controller: object) -> Controller:
    """``controller`` if it follows the :class:`Controller` protocol, else HilConfigError."""
    if not isinstance(controller, Controller):
        raise HilConfigError(
            f"{type(controller).__name__} is not a controller: it needs reset() and step(stamp_ns, q)"
        )
    return controller


def check_wiring(block: Block, available: Mapping[str, Any], role: str) -> None:
    """Every declared input port of ``block`` is among the port values ``available`` (HilConfigError)."""
    missing = [p for p in block.inputs if p not in available]
    if missing:
        raise HilConfigError(
            f"the {role} ({type(block).__name__}) reads port(s) {', '.join(missing)} that no block before "
            f"it provides (available: {', '.join(available)})"
        )
