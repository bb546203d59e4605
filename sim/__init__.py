"""Newton models of the target robots, ground-truth dynamics, and data sets.

Entry point: :func:`load_system` (``"pendulum2"``, ``"cartpole"``, ``"furuta"``, ``"wam4"``, or a
URDF/MJCF path). The returned :class:`~sim.newton_system.NewtonSystem` implements the
:class:`~sim.protocol.DynamicsModel` protocol on numpy arrays with a leading batch axis.
"""

from __future__ import annotations

from pathlib import Path

from sim.errors import RobotFileError, UnknownSystemError
from sim.protocol import DynamicsModel
from sim.robots import ROBOTS, RobotSpec

__all__ = ["DynamicsModel", "ROBOTS", "RobotSpec", "known_systems", "load_system"]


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
