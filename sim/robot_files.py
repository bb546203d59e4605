"""A user's own fixed-base robot from a URDF or MJCF file, as a :class:`sim.robots.RobotSpec`.

The spec's ``name`` is the file's absolute path, so a data set, checkpoint or recording made from it
names a file that :func:`sim.load_system` can load again (and never a registered robot's name: a file
called ``furuta.urdf`` is not the Furuta pendulum and gets no closed form).

Checks, each a named error: the file parses into one fixed-base articulation of revolute/prismatic
joints (:class:`~sim.errors.RobotFileError`); every link's inertial data is physical -- a finite,
non-negative mass, a finite symmetric inertia tensor with non-negative principal moments that satisfy
the triangle inequality, no inertia without mass -- and the joint-space mass matrix is finite and
positive definite at sample states (:class:`~sim.errors.NonPhysicalInertiaError`). These run before
Newton's own inertia correction, which would silently change the robot.

A joint without position limits has ``±inf`` (continuous if revolute), as the registered robots.
Limits the file does not give (Newton's "no limit" values, or zero) get stated defaults: velocity
:data:`DEFAULT_QD_LIMIT_REVOLUTE` / :data:`DEFAULT_QD_LIMIT_PRISMATIC`, effort enough to hold the robot
against gravity anywhere in its range and accelerate all joints at :data:`DEFAULT_EFFORT_ACCEL` at
once (``max |g_j| + DEFAULT_EFFORT_ACCEL * max sum_k |H_jk|`` over sample states, rounded up to 2
significant digits).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import newton
import numpy as np

from sim.errors import NonPhysicalInertiaError, RobotFileError
from sim.robots import RobotSpec

_REVOLUTE, _PRISMATIC = int(newton.JointType.REVOLUTE), int(newton.JointType.PRISMATIC)
_ONE_DOF = {_REVOLUTE, _PRISMATIC}

NO_LIMIT = 1e5  # a position range, velocity or effort at or above this is "not given" (Newton: 1e10, 1e6)
DEFAULT_QD_LIMIT_REVOLUTE = 2.0 * math.pi  # rad/s (one revolution per second) where the file gives none
DEFAULT_QD_LIMIT_PRISMATIC = 1.0  # m/s where the file gives none
DEFAULT_EFFORT_ACCEL = 10.0  # rad/s² or m/s²: joint acceleration the default effort limit allows
UNLIMITED_PRISMATIC_RANGE = 1.0  # m: half range of the sample states of an unlimited prismatic joint
INERTIA_RTOL = 1e-6  # relative tolerance of the symmetry / eigenvalue / triangle checks
MASS_MATRIX_RCOND = 1e-9  # smallest eigenvalue of H relative to its largest for a non-singular H
CHECK_STATES = 16  # sample states of the mass-matrix check
CHECK_SEED = 0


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


def inertia_problem(mass: float, inertia: np.ndarray) -> str | None:
    """Why ``mass`` (kg) and ``inertia`` ``[3, 3]`` (kg·m², about the COM) are not a rigid body's, or None."""
    inertia = np.asarray(inertia, dtype=np.float64).reshape(3, 3)
    if not math.isfinite(mass):
        return f"non-finite mass ({mass} kg)"
    if mass < 0.0:
        return f"negative mass ({mass} kg)"
    if not np.isfinite(inertia).all():
        return "non-finite inertia tensor"
    scale = max(float(np.abs(inertia).max()), 1e-300)
    if mass == 0.0:
        return None if not inertia.any() else "inertia without mass (mass 0 kg, inertia tensor not zero)"
    if np.abs(inertia - inertia.T).max() > INERTIA_RTOL * scale:
        return "inertia tensor is not symmetric"
    e = np.linalg.eigvalsh(0.5 * (inertia + inertia.T))
    tol = INERTIA_RTOL * max(float(e[-1]), 0.0)
    if e[0] < -tol:
        return f"negative principal moment of inertia ({e[0]:.6g} kg·m²)"
    if e[0] + e[1] < e[2] - tol:
        return f"principal moments {np.round(e, 9).tolist()} kg·m² violate the triangle inequality"
    return None


def _number(text: str | None, default: float = 0.0) -> float:
    try:
        return default if text is None else float(text)
    except ValueError:
        return math.nan


def _file_inertials(path: Path) -> list[tuple[str, float, np.ndarray]]:
    """``(link, mass kg, inertia [3, 3] kg·m²)`` of every ``<inertial>`` as written in the file.

    Read before Newton's importers, which clamp a negative MJCF mass to 0 silently. An unreadable XML
    gives ``[]`` (the importer reports it).
    """
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError):
        return []
    out = []
    if path.suffix.lower() == ".urdf":
        for link in root.iter("link"):
            inertial = link.find("inertial")
            if inertial is None:
                continue
            mass_el, inertia_el = inertial.find("mass"), inertial.find("inertia")
            mass = _number(None if mass_el is None else mass_el.get("value"))
            a = {} if inertia_el is None else inertia_el.attrib
            xx, yy, zz, xy, xz, yz = (_number(a.get(k)) for k in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz"))
            out.append((link.get("name", "?"), mass, np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])))
        return out
    for body in root.iter("body"):
        inertial = body.find("inertial")
        if inertial is None:
            continue
        mass = _number(inertial.get("mass"))
        if inertial.get("diaginertia") is not None:
            d = [_number(x) for x in inertial.get("diaginertia", "").split()]
            inertia = np.diag(d) if len(d) == 3 else np.full((3, 3), math.nan)
        else:
            f = [_number(x) for x in inertial.get("fullinertia", "0 0 0 0 0 0").split()]
            if len(f) != 6:
                f = [math.nan] * 6
            xx, yy, zz, xy, xz, yz = f
            inertia = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
        out.append((body.get("name", "?"), mass, inertia))
    return out


def _check_file_inertia(path: Path) -> None:
    """Raise NonPhysicalInertiaError for the first link whose inertial data, as written, is not physical."""
    for label, mass, inertia in _file_inertials(path):
        problem = inertia_problem(mass, inertia)
        if problem is not None:
            raise NonPhysicalInertiaError(f"{path}: link {label!r} has {problem}")


def _check_builder_inertia(builder: newton.ModelBuilder, path: Path) -> None:
    """The same check on the links as Newton's importer stored them (before its own correction)."""
    for i, mass in enumerate(builder.body_mass):
        label = builder.body_label[i] if i < len(builder.body_label) else f"body {i}"
        problem = inertia_problem(float(mass), np.array(builder.body_inertia[i], dtype=np.float64))
        if problem is not None:
            raise NonPhysicalInertiaError(f"{path}: link {str(label).split('/')[-1]!r} has {problem}")


def _given(values: np.ndarray) -> np.ndarray:
    """Which limits a file gives: finite, positive and below :data:`NO_LIMIT`."""
    return np.isfinite(values) & (values > 0.0) & (values < NO_LIMIT)


def _sample_states(spec: RobotSpec, prismatic: np.ndarray) -> np.ndarray:
    """``[CHECK_STATES, n]`` positions: 0 and random ones in the joint box (±π continuous joints)."""
    lim = spec.q_limits.copy()
    unlimited = ~np.isfinite(lim).all(1)
    lim[unlimited & ~prismatic] = [-math.pi, math.pi]
    lim[unlimited & prismatic] = [-UNLIMITED_PRISMATIC_RANGE, UNLIMITED_PRISMATIC_RANGE]
    rng = np.random.default_rng(CHECK_SEED)
    q = rng.uniform(lim[:, 0], lim[:, 1], (CHECK_STATES, spec.n_dof))
    q[0] = np.clip(0.0, lim[:, 0], lim[:, 1])
    return q


def _round_up(x: np.ndarray) -> np.ndarray:
    """Round up to 2 significant digits (a stated limit, not float noise)."""
    x = np.asarray(x, dtype=np.float64)
    mag = 10.0 ** (np.floor(np.log10(np.maximum(x, 1e-300))) - 1)
    return np.ceil(x / mag) * mag


def _check_dynamics(spec: RobotSpec, path: Path, prismatic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """H and g at the sample states; raise NonPhysicalInertiaError where H is not positive definite."""
    from sim.newton_system import NewtonSystem

    system = NewtonSystem(spec, damping=False, chunk=CHECK_STATES)
    q = _sample_states(spec, prismatic)
    H, g = system.mass_matrix(q), system.gravity(q)
    if not (np.isfinite(H).all() and np.isfinite(g).all()):
        raise NonPhysicalInertiaError(
            f"{path}: the mass matrix or gravity is not finite at q = {q[0].tolist()}"
        )
    eig = np.linalg.eigvalsh(0.5 * (H + np.transpose(H, (0, 2, 1))))
    bad = eig[:, 0] <= MASS_MATRIX_RCOND * np.maximum(eig[:, -1], 1e-300)
    if bad.any():
        b = int(np.flatnonzero(bad)[0])
        j = int(np.argmin(np.diagonal(H[b])))
        raise NonPhysicalInertiaError(
            f"{path}: the joint-space mass matrix is singular at q = {np.round(q[b], 4).tolist()} "
            f"(joint {spec.joint_names[j]!r} moves no mass or inertia: a link without inertial data?)"
        )
    return H, g


def spec_from_file(path: Path) -> RobotSpec:
    """Parse and check ``path``; raise :class:`RobotFileError` / :class:`NonPhysicalInertiaError`."""
    path = Path(path)
    if not path.is_file():
        raise RobotFileError(f"{path}: robot file not found")
    _check_file_inertia(path)  # as written: the MJCF importer clamps a negative mass to 0
    builder = _builder_from_file(path)
    _check_builder_inertia(builder, path)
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
    prismatic = np.array([t == _PRISMATIC for t in moving])
    lower = model.joint_limit_lower.numpy().astype(np.float64)
    upper = model.joint_limit_upper.numpy().astype(np.float64)
    effort = model.joint_effort_limit.numpy().astype(np.float64)
    vel = model.joint_velocity_limit.numpy().astype(np.float64)
    damping = model.joint_damping.numpy().astype(np.float64) if model.joint_damping is not None else None
    gravity = float(np.linalg.norm(np.asarray(model.gravity.numpy()).reshape(-1, 3)[0]))
    unlimited = ~np.isfinite(lower) | ~np.isfinite(upper) | (upper - lower >= NO_LIMIT)
    spec = RobotSpec(
        name=str(path.resolve()),
        joint_names=tuple(str(lab).split("/")[-1] for lab in labels),
        q_limits=np.where(unlimited[:, None], [-np.inf, np.inf], np.stack([lower, upper], axis=1)),
        qd_limits=vel,
        tau_limits=effort,
        actuated=np.ones(n, dtype=bool),
        continuous=unlimited & ~prismatic,
        damping=np.zeros(n) if damping is None else damping,
        gravity=gravity,
        build=functools.partial(_builder_from_file, path),
    )
    H, g = _check_dynamics(spec, path, prismatic)
    default_qd = np.where(prismatic, DEFAULT_QD_LIMIT_PRISMATIC, DEFAULT_QD_LIMIT_REVOLUTE)
    default_tau = _round_up(np.abs(g).max(0) + DEFAULT_EFFORT_ACCEL * np.abs(H).sum(2).max(0))
    return dataclasses.replace(
        spec,
        qd_limits=np.where(_given(vel), vel, default_qd),
        tau_limits=np.where(_given(effort), effort, default_tau),
    )
