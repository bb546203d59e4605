"""A user's own fixed-base robot from a URDF or MJCF file, as a :class:`sim.robots.RobotSpec`."""

from __future__ import annotations

import functools
from pathlib import Path

import newton
import numpy as np

from sim.errors import RobotFileError
from sim.robots import RobotSpec

_ONE_DOF = {int(newton.JointType.REVOLUTE), int(newton.JointType.PRISMATIC)}


def _builder_from_file(path: Path) -> newton.ModelBuilder:
    b = newton.ModelBuilder(up_axis=newton.Axis.Z)
    try:
        if path.suffix.lower() == ".urdf":
            b.add_urdf(str(path), floating=False)
        else:
            b.add_mjcf(str(path))  # joints as the file defines them (a root hinge stays a hinge)
    except Exception as exc:  # the parsers raise many kinds; name the file and the cause
        raise RobotFileError(f"{path}: cannot parse robot file: {type(exc).__name__}: {exc}") from exc
    return b


def spec_from_file(path: Path) -> RobotSpec:
    """Parse ``path`` once to read joints and limits; raise :class:`RobotFileError` if unusable."""
    path = Path(path)
    if not path.is_file():
        raise RobotFileError(f"{path}: robot file not found")
    builder = _builder_from_file(path)
    try:
        model = builder.finalize(device="cpu")
    except Exception as exc:
        raise RobotFileError(f"{path}: Newton cannot build the model: {exc}") from exc
    types = model.joint_type.numpy()
    moving = [int(t) for t in types if int(t) != int(newton.JointType.FIXED)]
    if not moving or any(t not in _ONE_DOF for t in moving) or model.articulation_count != 1:
        raise RobotFileError(
            f"{path}: need one fixed-base articulation of revolute/prismatic joints, "
            f"got joint types {sorted(set(moving))} in {model.articulation_count} articulation(s)"
        )
    n = model.joint_dof_count
    labels = [lab for lab, t in zip(model.joint_label, types, strict=True) if int(t) in _ONE_DOF]
    lower = model.joint_limit_lower.numpy().astype(np.float64)
    upper = model.joint_limit_upper.numpy().astype(np.float64)
    effort = model.joint_effort_limit.numpy().astype(np.float64)
    vel = model.joint_velocity_limit.numpy().astype(np.float64)
    damping = model.joint_damping.numpy().astype(np.float64) if model.joint_damping is not None else None
    gravity = float(np.linalg.norm(np.asarray(model.gravity.numpy()).reshape(-1, 3)[0]))
    return RobotSpec(
        name=path.stem,
        joint_names=tuple(str(lab).split("/")[-1] for lab in labels),
        q_limits=np.stack([lower, upper], axis=1),
        qd_limits=vel,
        tau_limits=effort,
        actuated=np.ones(n, dtype=bool),
        continuous=~np.isfinite(lower) | (upper - lower > 1e5),
        damping=np.zeros(n) if damping is None else damping,
        gravity=gravity,
        build=functools.partial(_builder_from_file, path),
    )
