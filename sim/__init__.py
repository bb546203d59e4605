"""Newton models of the target robots, ground-truth dynamics, and data sets.

Entry point: :func:`load_system` (``"pendulum2"``, ``"cartpole"``, ``"furuta"``, ``"wam4"``, or a
URDF/MJCF path). The returned :class:`~sim.newton_system.NewtonSystem` implements the
:class:`~sim.protocol.DynamicsModel` protocol on numpy arrays with a leading batch axis.

The names of ``__all__`` are the package's front door. ``import sim`` is light (numpy): Newton and
Warp load with the first :func:`load_system`, scipy with the first generator; each exported name's
module is imported on first access (PEP 562).
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from sim.errors import (
    DatasetError,
    DelanError,
    DivergenceError,
    NonFiniteError,
    RobotFileError,
    ShapeError,
    UnknownSystemError,
)
from sim.protocol import DynamicsModel
from sim.robots import ROBOTS, RobotSpec

_LAZY = {  # submodule: the names it exports, imported on first access
    "analytic": ("ClosedFormModel", "analytic_model"),
    "datasets": ("Dataset", "dataset_info", "load_dataset", "save_dataset"),
    "generators": (
        "character",
        "generate",
        "label_samples",
        "release",
        "torque_profile",
        "uniform",
        "uniform_test_trajectories",
    ),
    "integrate": ("rk4_step", "rollout_rk4"),
    "newton_system": ("NewtonSystem",),
    "rigid_body": ("RigidBodyModel", "rigid_body_model"),
}
_ORIGIN = {name: module for module, names in _LAZY.items() for name in names}

__all__ = [
    "DatasetError",
    "DelanError",
    "DivergenceError",
    "DynamicsModel",
    "NonFiniteError",
    "ROBOTS",
    "RobotFileError",
    "RobotSpec",
    "ShapeError",
    "UnknownSystemError",
    "known_systems",
    "load_system",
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


def known_systems() -> list[str]:
    """Names accepted by :func:`load_system`."""
    return sorted(ROBOTS)


def load_system(name_or_path: str | Path, damping: bool = True, chunk: int = 1024):
    """Load a robot's ground-truth dynamics.

    Args:
        name_or_path: a registered name (see :func:`known_systems`) or a ``.urdf``/``.xml``/``.mjcf``
            file of a fixed-base robot with 1-DoF joints.
        damping: include the robot's viscous joint damping in forward/inverse/simulate.
        chunk: largest batch evaluated in one Newton launch.

    Raises:
        UnknownSystemError: an unknown name (the message lists the known systems).
        RobotFileError: a file that is missing or cannot be parsed (the message names it).
    """
    from sim.newton_system import NewtonSystem

    key = str(name_or_path)
    if key in ROBOTS:
        return NewtonSystem(ROBOTS[key], damping=damping, chunk=chunk)
    path = Path(key)
    if path.suffix.lower() in {".urdf", ".xml", ".mjcf"}:
        from sim.robot_files import spec_from_file

        return NewtonSystem(spec_from_file(path), damping=damping, chunk=chunk)
    if path.exists():
        raise RobotFileError(
            f"{path}: unsupported robot file type {path.suffix!r} (use .urdf, .xml or .mjcf)"
        )
    raise UnknownSystemError(
        f"unknown system {key!r}; known systems: {', '.join(known_systems())} (or a .urdf/.xml/.mjcf path)"
    )
