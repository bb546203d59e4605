"""The kinematic tree of a robot, read from its Newton model: the description every rigid-body
computation of :mod:`sim.rigid_body` (numpy) and :mod:`warp_kernels.tree_dynamics` (Warp) runs on.

:func:`tree_from_model` reads a finalized ``newton.Model`` (revolute, prismatic and fixed joints; any
other joint type raises :class:`sim.errors.UnsupportedJointError`) into a :class:`KinematicTree`: per
joint its parent, type, unit axis (joint frame), parent->joint transform ``joint_X_p`` and
child->joint transform ``joint_X_c`` (Newton: ``X_wc = X_wp X_p X_j(q) X_c^-1``); gravity; the
nominal inertial parameters, armature and viscous damping. :func:`tree_from_spec` builds the Newton
model of a :class:`sim.robots.RobotSpec` first (a registered robot or a URDF/MJCF robot file).
Newton stores COMs, inertias and transforms in float32, so the nominal parameters are
float32-accurate (~6e-8 relative), the computations on them float64.

Parameters ``theta [..., P]`` with ``P = 10 nb + 2 n`` (:attr:`KinematicTree.n_params`), body by body in
Newton's body order (bodies on fixed joints included), 10 each
``[m, m c_x, m c_y, m c_z, Ixx, Ixy, Ixz, Iyy, Iyz, Izz]`` (kg, kg m, kg m^2): first moment and
rotational inertia about the BODY FRAME ORIGIN in body coordinates (``I_o = I_c + m (|c|^2 1 - c c^T)``);
then one armature (reflected inertia, kg m^2 or kg, ``tau_j += a_j qdd_j``) and one viscous damping
coefficient (N m s/rad or N s/m, ``tau_j += d_j qd_j``) per DoF. Joint index j is Newton's DoF index
(``joint_qd_start``). The dynamics are linear and homogeneous in ``theta``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from sim.errors import UnsupportedJointError

PARAMS_PER_BODY = 10
REVOLUTE, PRISMATIC, FIXED = "revolute", "prismatic", "fixed"
JOINT_CODES = {REVOLUTE: 0, PRISMATIC: 1, FIXED: 2}  # the joint types as the Warp kernels number them


def body_params(mass: float, com, inertia_com) -> np.ndarray:
    """The 10 parameters ``[10]`` of one body from its mass (kg), COM ``[3]`` (m, body frame) and
    inertia about the COM ``[3, 3]`` (kg m^2)."""
    c = np.asarray(com, dtype=np.float64)
    i_o = np.asarray(inertia_com, dtype=np.float64) + mass * (c @ c * np.eye(3) - np.outer(c, c))
    return np.array([mass, *(mass * c), i_o[0, 0], i_o[0, 1], i_o[0, 2], i_o[1, 1], i_o[1, 2], i_o[2, 2]])


def split_body_params(th: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Inverse of :func:`body_params`: mass (kg), COM ``[3]`` (m) and inertia about the COM ``[3, 3]``."""
    m, h = float(th[0]), np.asarray(th[1:4], dtype=np.float64)
    i_o = sym3(th[4:10])
    c = h / m
    return m, c, i_o - m * (c @ c * np.eye(3) - np.outer(c, c))


def sym3(p) -> np.ndarray:
    """The symmetric 3x3 matrix of ``[xx, xy, xz, yy, yz, zz]``."""
    ixx, ixy, ixz, iyy, iyz, izz = (float(v) for v in p)
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


@dataclass(frozen=True, eq=False)
class KinematicTree:
    """A tree of rigid bodies on revolute, prismatic or fixed joints (one joint per body; float64 numpy).

    Attributes (``nb`` joints = bodies, in processing order j (parents first); ``n`` DoFs):
        name: the system's name.
        parent: ``[nb]`` index j (in this order) of the parent body's joint, -1 for the world.
        kinds: ``[nb]`` ``"revolute"``, ``"prismatic"`` or ``"fixed"`` (rigid attachment, no DoF).
        dof: ``[nb]`` column of q / qd / qdd / tau of joint j (-1 for a fixed joint).
        body: ``[nb]`` Newton body index of joint j's child (its slot in theta).
        axis: ``[nb, 3]`` unit joint axis in the joint frame (zeros for a fixed joint).
        R_p, t_p: ``[nb, 3, 3]``, ``[nb, 3]`` joint frame in the parent body frame (joint_X_p).
        R_c, t_c: ``[nb, 3, 3]``, ``[nb, 3]`` joint frame in the child body frame (joint_X_c).
        gravity: ``[3]`` world gravity (m/s^2).
        theta_bodies: ``[nb, 10]`` nominal body parameters (Newton body order).
        armature: ``[n]`` nominal armature per DoF.
        damping: ``[n]`` nominal viscous damping per DoF.
    """

    name: str
    parent: tuple[int, ...]
    kinds: tuple[str, ...]
    dof: tuple[int, ...]
    body: tuple[int, ...]
    axis: np.ndarray
    R_p: np.ndarray
    t_p: np.ndarray
    R_c: np.ndarray
    t_c: np.ndarray
    gravity: np.ndarray
    theta_bodies: np.ndarray
    armature: np.ndarray
    damping: np.ndarray

    @property
    def n_dof(self) -> int:
        return sum(d >= 0 for d in self.dof)

    @property
    def n_bodies(self) -> int:
        return len(self.parent)

    @property
    def n_params(self) -> int:
        """``P = 10 nb + 2 n``: body parameters, armature, viscous damping."""
        return PARAMS_PER_BODY * self.n_bodies + 2 * self.n_dof

    @property
    def theta0(self) -> np.ndarray:
        """Nominal parameters ``[P]`` (module docstring for the layout)."""
        return np.concatenate([self.theta_bodies.reshape(-1), self.armature, self.damping])

    def split(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Views of ``theta [..., P]``: bodies ``[..., 10 nb]``, armature and damping ``[..., n]``."""
        k, n = PARAMS_PER_BODY * self.n_bodies, self.n_dof
        return theta[..., :k], theta[..., k : k + n], theta[..., k + n : k + 2 * n]

    @cached_property
    def motion_subspace(self) -> tuple[np.ndarray, np.ndarray]:
        """``(s_w, s_v)`` ``[nb, 3]`` each: the joint's unit twist in child-body coordinates at the
        body origin (revolute: rotation about the axis through the joint origin ``t_c``; prismatic:
        translation; fixed: zero)."""
        s_w, s_v = np.zeros((self.n_bodies, 3)), np.zeros((self.n_bodies, 3))
        for j, kind in enumerate(self.kinds):
            a_c = self.R_c[j] @ self.axis[j]
            if kind == REVOLUTE:
                s_w[j], s_v[j] = a_c, np.cross(self.t_c[j], a_c)
            elif kind == PRISMATIC:
                s_v[j] = a_c
        return s_w, s_v

    @cached_property
    def pose_constants(self) -> PoseConstants:
        """The joint-pose constants (:class:`PoseConstants`)."""
        nb = self.n_bodies
        A, B, C, ax_p = np.zeros((nb, 3, 3)), np.zeros((nb, 3, 3)), np.zeros((nb, 3, 3)), np.zeros((nb, 3))
        for j, kind in enumerate(self.kinds):
            Rp, Rct = self.R_p[j], self.R_c[j].T
            A[j] = Rp @ Rct
            if kind == REVOLUTE:
                a = self.axis[j]
                K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
                B[j], C[j] = Rp @ K @ Rct, Rp @ K @ K @ Rct
            elif kind == PRISMATIC:
                ax_p[j] = Rp @ self.axis[j]
        return PoseConstants(A, B, C, ax_p)


@dataclass(frozen=True)
class PoseConstants:
    """Per joint j, the child pose in the parent frame at joint coordinate x: rotation
    ``R(x) = A + sin(x) B + (1 - cos(x)) C`` (revolute, Rodrigues' formula between ``joint_X_p`` and
    ``joint_X_c``; ``A`` otherwise) and origin ``r(x) = t_p + x ax_p - R(x) t_c`` (``ax_p`` zero unless
    prismatic). Shapes ``[nb, 3, 3]`` and ``[nb, 3]``."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    ax_p: np.ndarray


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[N, 3, 3]`` of unit quaternions ``[N, 4]`` (x, y, z, w; Warp's order)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _processing_order(name: str, parent_b: np.ndarray, child_b: np.ndarray) -> list[int]:
    """Joint indices with every parent body placed before its children."""
    order: list[int] = []
    placed: set[int] = set()
    while len(order) < len(parent_b):
        progress = False
        for j in range(len(parent_b)):
            if j not in order and (parent_b[j] < 0 or parent_b[j] in placed):
                order.append(j)
                placed.add(int(child_b[j]))
                progress = True
        if not progress:
            raise UnsupportedJointError(f"{name or 'model'}: the joints do not form a tree")
    return order


def tree_from_model(model, name: str = "", damping=None) -> KinematicTree:
    """The kinematic tree of a finalized ``newton.Model`` (a revolute, prismatic or fixed joint per body).

    Args:
        model: ``newton.Model`` (numpy copies of its arrays are taken).
        name: the system's name (for messages).
        damping: ``[n]`` viscous damping per DoF (default zeros: Newton's model does not hold it).

    Raises:
        UnsupportedJointError: a joint that is not revolute, prismatic or fixed (names it and its
            type), a body without a joint, a body driven by two joints, or joints that form no tree.
    """
    import newton

    jt = newton.JointType
    supported = {int(jt.PRISMATIC): PRISMATIC, int(jt.REVOLUTE): REVOLUTE, int(jt.FIXED): FIXED}
    jtype = model.joint_type.numpy()
    parent_b, child_b = model.joint_parent.numpy(), model.joint_child.numpy()
    qd_start = model.joint_qd_start.numpy()
    labels = list(getattr(model, "joint_label", [])) or [f"joint {j}" for j in range(len(jtype))]
    for j, t in enumerate(jtype):
        if int(t) not in supported:
            raise UnsupportedJointError(
                f"{name or 'model'}: joint {labels[j]!r} is of type {newton.JointType(int(t)).name}; "
                "the kinematic tree supports only REVOLUTE, PRISMATIC and FIXED joints"
            )
    nb = int(model.body_count)
    if len(set(child_b.tolist())) != len(child_b) or len(child_b) != nb:
        raise UnsupportedJointError(
            f"{name or 'model'}: every body needs exactly one joint ({nb} bodies, {len(child_b)} joints)"
        )
    order = _processing_order(name, parent_b, child_b)
    pos_of_body = {int(child_b[j]): i for i, j in enumerate(order)}
    Xp, Xc = model.joint_X_p.numpy().astype(np.float64), model.joint_X_c.numpy().astype(np.float64)
    moving = [supported[int(jtype[j])] != FIXED for j in order]
    axes = model.joint_axis.numpy().astype(np.float64)
    axis = np.stack([axes[qd_start[j]] if mv else np.zeros(3) for j, mv in zip(order, moving, strict=True)])
    axis[moving] /= np.linalg.norm(axis[moving], axis=-1, keepdims=True)
    mass = model.body_mass.numpy().astype(np.float64)
    com = model.body_com.numpy().astype(np.float64)
    inertia = model.body_inertia.numpy().astype(np.float64)
    n = int(model.joint_dof_count)
    return KinematicTree(
        name=name,
        parent=tuple(-1 if parent_b[j] < 0 else pos_of_body[int(parent_b[j])] for j in order),
        kinds=tuple(supported[int(jtype[j])] for j in order),
        dof=tuple(int(qd_start[j]) if mv else -1 for j, mv in zip(order, moving, strict=True)),
        body=tuple(int(child_b[j]) for j in order),
        axis=axis,
        R_p=_quat_to_matrix(Xp[order, 3:]),
        t_p=Xp[order, :3],
        R_c=_quat_to_matrix(Xc[order, 3:]),
        t_c=Xc[order, :3],
        gravity=np.asarray(model.gravity.numpy(), dtype=np.float64).reshape(-1, 3)[0],
        theta_bodies=np.stack([body_params(mass[b], com[b], inertia[b]) for b in range(nb)]),
        armature=model.joint_armature.numpy().astype(np.float64)[:n],
        damping=np.zeros(n) if damping is None else np.asarray(damping, dtype=np.float64).copy(),
    )


def tree_from_spec(spec, damping: bool = True) -> KinematicTree:
    """The tree of a :class:`sim.robots.RobotSpec` (its Newton model built on the CPU; a registered
    robot's tree is read from :mod:`sim.tree_cache` once built, without importing Newton); viscous
    damping ``spec.damping`` when ``damping``, else zeros."""
    from sim.newton_options import apply_requested
    from sim.tree_cache import cached_tree

    def build() -> KinematicTree:
        apply_requested()  # before Newton's modules compile (sim.newton_options)
        return tree_from_model(spec.build().finalize(device="cpu"), spec.name)

    tree = cached_tree(spec, build)
    n = tree.n_dof
    return replace(
        tree, damping=np.asarray(spec.damping, dtype=np.float64).copy() if damping else np.zeros(n)
    )
