"""Kinematic trees read from Newton models, and their inverse dynamics linear in the inertial parameters.

:func:`tree_from_model` reads a finalized ``newton.Model`` (revolute, prismatic and fixed joints;
any other joint type raises :class:`learners.errors.UnsupportedJointError`) into a
:class:`KinematicTree`: per joint its parent body, type, unit axis (joint frame), parent->joint
transform ``joint_X_p`` and child->joint transform ``joint_X_c`` (Newton:
``X_wc = X_wp X_p X_j(q) X_c^-1``), armature; gravity; and the nominal inertial parameters ``theta0``
(Newton stores COMs, inertias and transforms in float32, so ``theta0`` is float32-accurate, ~6e-8
relative). :func:`tree_from_system` does this for any name or robot file ``sim.load_system`` knows.

Parameters ``theta [..., P]``, body by body (Newton's body order, bodies on fixed joints included), 10 each
``[m, m c_x, m c_y, m c_z, Ixx, Ixy, Ixz, Iyy, Iyz, Izz]`` (kg, kg m, kg m^2): first moment and
rotational inertia about the BODY FRAME ORIGIN, in body coordinates (``I_o = I_c + m (|c|^2 1 - c c^T)``);
then, if ``armature``, one reflected inertia per DoF (kg m^2 or kg, Newton's ``joint_armature``,
``tau_j += a_j qdd_j``); then, if ``friction``, one viscous coefficient per DoF (N m s/rad or N s/m,
``tau_j += d_j qd_j``). Joint index j is Newton's DoF index (``joint_qd_start``).

:meth:`KinematicTree.inverse_dynamics` is Featherstone's spatial recursive Newton-Euler algorithm in
body coordinates (torch, float64); it is linear and homogeneous in ``theta``, so the regressor column
k is the inverse dynamics at ``theta = e_k`` (:meth:`KinematicTree.regressor`). ``energy`` gives
T (body twists, armature included) and V = -sum_i m_i g . p_com,i (Newton's convention in
:meth:`sim.newton_system.NewtonSystem.energy`, same zero).

Physically consistent parameters (:meth:`KinematicTree.consistent_theta`): per body the 4x4
pseudo-inertia ``J = [[Sigma, h], [h^T, m]]`` (``Sigma = 1/2 tr(I_o) 1 - I_o``, the second moment of the
mass about the origin) as a scaled log-Cholesky factor, ``J = S L L^T S`` with ``diag(L) = exp(.)``:
J SPD is exactly "m > 0, COM inertia SPD and satisfying the triangle inequalities" (realisable by a
positive density). Armature and friction are squares (>= 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from learners.errors import UnsupportedJointError

PARAMS_PER_BODY = 10
REVOLUTE, PRISMATIC, FIXED = "revolute", "prismatic", "fixed"
_PSEUDO_FLOOR = 1e-10  # relative eigenvalue floor when projecting a nominal pseudo-inertia onto SPD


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


def body_params(mass: float, com, inertia_com) -> np.ndarray:
    """The 10 parameters of one body from its mass (kg), COM (m) and inertia about the COM (kg m^2)."""
    c = np.asarray(com, dtype=np.float64)
    i_o = np.asarray(inertia_com, dtype=np.float64) + mass * (c @ c * np.eye(3) - np.outer(c, c))
    return np.array([mass, *(mass * c), i_o[0, 0], i_o[0, 1], i_o[0, 2], i_o[1, 1], i_o[1, 2], i_o[2, 2]])


def split_body_params(th: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Inverse of :func:`body_params`: mass, COM ``[3]`` and inertia about the COM ``[3, 3]``."""
    m, h = float(th[0]), np.asarray(th[1:4], dtype=np.float64)
    i_o = _sym(th[4:10])
    c = h / m
    return m, c, i_o - m * (c @ c * np.eye(3) - np.outer(c, c))


def _sym(p) -> np.ndarray:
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
        armature_nominal: ``[n]`` nominal armature per DoF.
        damping_nominal: ``[n]`` nominal viscous damping per DoF (theta0's friction entries).
        armature, friction: include those parameter blocks.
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
    armature_nominal: np.ndarray
    damping_nominal: np.ndarray
    armature: bool = True
    friction: bool = False

    # ---- sizes and nominal parameters -------------------------------------------------------
    @property
    def n_dof(self) -> int:
        return sum(d >= 0 for d in self.dof)

    @property
    def n_bodies(self) -> int:
        return len(self.parent)

    @property
    def n_params(self) -> int:
        n = self.n_dof
        return PARAMS_PER_BODY * self.n_bodies + (n if self.armature else 0) + (n if self.friction else 0)

    @property
    def theta0(self) -> np.ndarray:
        """Nominal parameters ``[P]`` from the Newton model (float64 copy of float32 values)."""
        parts = [self.theta_bodies.reshape(-1)]
        if self.armature:
            parts.append(self.armature_nominal)
        if self.friction:
            parts.append(self.damping_nominal)
        return np.concatenate(parts)

    def config(self) -> dict:
        return dict(system=self.name, armature=self.armature, friction=self.friction)

    def _blocks(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        n, k = self.n_dof, PARAMS_PER_BODY * self.n_bodies
        arm = theta[..., k : k + n] if self.armature else None
        k += n if self.armature else 0
        fri = theta[..., k : k + n] if self.friction else None
        return theta[..., : PARAMS_PER_BODY * self.n_bodies], arm, fri

    # ---- kinematics -------------------------------------------------------------------------
    def _consts(self, dtype) -> dict[str, torch.Tensor]:
        t = {k: torch.as_tensor(getattr(self, k), dtype=dtype) for k in ("axis", "R_p", "t_p", "R_c", "t_c")}
        t["gravity"] = torch.as_tensor(self.gravity, dtype=dtype)
        s_w, s_v = [], []
        for j, kind in enumerate(self.kinds):
            a_c = t["R_c"][j] @ t["axis"][j]  # axis in child coordinates
            if kind == REVOLUTE:  # rotation about the line through the joint origin t_c
                s_w.append(a_c)
                s_v.append(_cross(t["t_c"][j], a_c))
            elif kind == FIXED:
                s_w.append(torch.zeros_like(a_c))
                s_v.append(torch.zeros_like(a_c))
            else:
                s_w.append(torch.zeros_like(a_c))
                s_v.append(a_c)
        t["s_w"], t["s_v"] = torch.stack(s_w), torch.stack(s_v)
        return t

    def _joint_transform(self, c: dict, j: int, qj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Child pose in the parent frame: rotation ``R_pc [..., 3, 3]``, origin ``r [..., 3]``."""
        a = c["axis"][j]
        eye = torch.eye(3, dtype=qj.dtype)
        if self.kinds[j] == REVOLUTE:
            K = torch.zeros(3, 3, dtype=qj.dtype)
            K[0, 1], K[0, 2], K[1, 2] = -a[2], a[1], -a[0]
            K = K - K.T
            s, co = torch.sin(qj)[..., None, None], torch.cos(qj)[..., None, None]
            R_j = eye + s * K + (1 - co) * (K @ K)
            t_j = torch.zeros(*qj.shape, 3, dtype=qj.dtype)
        elif self.kinds[j] == FIXED:
            R_j, t_j = eye, torch.zeros(3, dtype=qj.dtype)
        else:
            R_j = eye.expand(*qj.shape, 3, 3)
            t_j = qj[..., None] * a
        R_pj = c["R_p"][j]
        R = R_pj @ R_j @ c["R_c"][j].T
        r = c["t_p"][j] + _mv(R_pj, t_j) - _mv(R, c["t_c"][j])
        return R, r

    def _forward(self, q, qd, qdd, gravity: bool, poses: bool = False):
        """Body twists (w, v), spatial accelerations (al, a) and optionally world poses, per joint."""
        c = self._consts(q.dtype)
        zero = torch.zeros(*q.shape[:-1], 3, dtype=q.dtype)
        base_a = -c["gravity"] + zero if gravity else zero
        out = []
        zq = torch.zeros_like(q[..., :1])  # a fixed joint's coordinate, velocity and acceleration
        for j in range(self.n_bodies):
            d, p = self.dof[j], self.parent[j]
            qj, qdj, qddj = (x[..., d : d + 1] if d >= 0 else zq for x in (q, qd, qdd))
            R, r = self._joint_transform(c, j, qj[..., 0])
            if p < 0:
                w_p = v_p = al_p = zero
                a_p = base_a
                Rw_p, pw_p = torch.eye(3, dtype=q.dtype), zero
            else:
                w_p, v_p, al_p, a_p = out[p]["w"], out[p]["v"], out[p]["al"], out[p]["a"]
                Rw_p, pw_p = out[p].get("Rw"), out[p].get("pw")
            sw, sv = c["s_w"][j], c["s_v"][j]
            vj_w, vj_v = sw * qdj, sv * qdj
            w = _mtv(R, w_p) + vj_w
            v = _mtv(R, v_p + _cross(w_p, r)) + vj_v
            al = _mtv(R, al_p) + sw * qddj + _cross(w, vj_w)
            a = _mtv(R, a_p + _cross(al_p, r)) + sv * qddj + _cross(w, vj_v) + _cross(v, vj_w)
            rec = dict(R=R, r=r, w=w, v=v, al=al, a=a, sw=sw, sv=sv)
            if poses:
                rec["Rw"], rec["pw"] = Rw_p @ R, pw_p + _mv(Rw_p, r)
            out.append(rec)
        return out

    # ---- dynamics ---------------------------------------------------------------------------
    def rigid_body_torque(self, theta, q, qd, qdd, gravity: bool = True) -> torch.Tensor:
        """RNEA ``tau [..., n]`` of the bodies alone (no armature, no friction)."""
        theta, q, qd, qdd = _f64(theta, q, qd, qdd)
        kin = self._forward(q, qd, qdd, gravity)
        bodies = self._blocks(theta)[0]
        n_b, f_b = [], []
        for j, k in enumerate(kin):
            th = bodies[..., PARAMS_PER_BODY * self.body[j] : PARAMS_PER_BODY * (self.body[j] + 1)]
            n_a, f_a = _inertia_apply(th, k["al"], k["a"])
            n_v, f_v = _inertia_apply(th, k["w"], k["v"])
            n_b.append(n_a + _cross(k["w"], n_v) + _cross(k["v"], f_v))
            f_b.append(f_a + _cross(k["w"], f_v))
        tau = [None] * self.n_dof
        for j in reversed(range(self.n_bodies)):
            k = kin[j]
            if self.dof[j] >= 0:
                tau[self.dof[j]] = (n_b[j] * k["sw"]).sum(-1) + (f_b[j] * k["sv"]).sum(-1)
            p = self.parent[j]
            if p >= 0:
                f_par = _mv(k["R"], f_b[j])
                n_b[p] = n_b[p] + _mv(k["R"], n_b[j]) + _cross(k["r"], f_par)
                f_b[p] = f_b[p] + f_par
        return torch.stack(torch.broadcast_tensors(*tau), -1)

    def inverse_dynamics(self, theta, q, qd, qdd) -> torch.Tensor:
        """``tau [..., n]`` (N m / N) = RNEA + armature qdd + friction qd; theta ``[..., P]``
        broadcast against q / qd / qdd ``[..., n]``; linear and homogeneous in theta."""
        theta, q, qd, qdd = _f64(theta, q, qd, qdd)
        tau = self.rigid_body_torque(theta, q, qd, qdd)
        _, arm, fri = self._blocks(theta)
        if arm is not None:
            tau = tau + arm * qdd
        if fri is not None:
            tau = tau + fri * qd
        return tau

    def regressor(self, q, qd, qdd, chunk: int = 4096) -> np.ndarray:
        """``A(q, qd, qdd) [B, n, P]`` with ``tau = A theta``: column k is the inverse dynamics at
        ``theta = e_k``. Computed body by body: a body's 10 unit parameters only load that body, so
        their wrenches are propagated up its ancestors alone (same numbers as the RNEA at e_k)."""
        q, qd, qdd = (torch.as_tensor(np.asarray(x), dtype=torch.float64) for x in (q, qd, qdd))
        n, nb = self.n_dof, self.n_bodies
        eye = torch.eye(PARAMS_PER_BODY, dtype=torch.float64)[:, None, :]  # [10, 1, 10]
        parts = []
        for i in range(0, q.shape[0], chunk):
            sl = slice(i, i + chunk)
            kin = self._forward(q[sl], qd[sl], qdd[sl], gravity=True)
            A = torch.zeros(q[sl].shape[0], n, self.n_params, dtype=torch.float64)
            for j in range(nb):
                k = kin[j]
                n_a, f_a = _inertia_apply(eye, k["al"], k["a"])  # [10, b, 3]
                n_v, f_v = _inertia_apply(eye, k["w"], k["v"])
                nn = n_a + _cross(k["w"], n_v) + _cross(k["v"], f_v)
                ff = f_a + _cross(k["w"], f_v)
                cols = slice(PARAMS_PER_BODY * self.body[j], PARAMS_PER_BODY * (self.body[j] + 1))
                a = j
                while True:
                    ka = kin[a]
                    if self.dof[a] >= 0:
                        A[:, self.dof[a], cols] = ((nn * ka["sw"]).sum(-1) + (ff * ka["sv"]).sum(-1)).T
                    if self.parent[a] < 0:
                        break
                    ff_p = _mv(ka["R"], ff)
                    nn, ff = _mv(ka["R"], nn) + _cross(ka["r"], ff_p), ff_p
                    a = self.parent[a]
            k0 = PARAMS_PER_BODY * nb
            idx = torch.arange(n)
            if self.armature:
                A[:, idx, k0 + idx] = qdd[sl]
                k0 += n
            if self.friction:
                A[:, idx, k0 + idx] = qd[sl]
            parts.append(A)
        return torch.cat(parts).numpy()

    def mass_matrix(self, theta, q) -> torch.Tensor:
        """``H(q) [..., n, n]`` (armature included): columns ``RNEA(q, 0, e_i)`` without gravity."""
        theta, q = _f64(theta, q)
        n = self.n_dof
        eye = torch.eye(n, dtype=q.dtype)
        z = torch.zeros_like(q)
        cols = [
            self.rigid_body_torque(theta, q, z, z + eye[i], gravity=False) for i in range(n)
        ]  # each [..., n] = H e_i
        H = torch.stack(cols, -1)
        arm = self._blocks(theta)[1]
        return H + torch.diag_embed(arm) if arm is not None else H

    def gravity_torque(self, theta, q) -> torch.Tensor:
        """``g(q) = dV/dq [..., n]``."""
        theta, q = _f64(theta, q)
        z = torch.zeros_like(q)
        return self.rigid_body_torque(theta, q, z, z)

    def coriolis(self, theta, q, qd) -> torch.Tensor:
        """``c(q, qd) = C(q, qd) qd [..., n]`` (no friction)."""
        theta, q, qd = _f64(theta, q, qd)
        return self.rigid_body_torque(theta, q, qd, torch.zeros_like(q), gravity=False)

    def energy(self, theta, q, qd) -> tuple[torch.Tensor, torch.Tensor]:
        """Kinetic T (body twists plus 1/2 a qd^2 of the armature) and potential
        ``V = -sum_i g . (m_i p_i + R_i h_i)`` (J), each ``[...]``."""
        theta, q, qd = _f64(theta, q, qd)
        kin = self._forward(q, qd, torch.zeros_like(q), gravity=False, poses=True)
        bodies, arm, _ = self._blocks(theta)
        g = torch.as_tensor(self.gravity, dtype=q.dtype)
        T, V = 0.0, 0.0
        for j, k in enumerate(kin):
            th = bodies[..., PARAMS_PER_BODY * self.body[j] : PARAMS_PER_BODY * (self.body[j] + 1)]
            m, h = th[..., 0], th[..., 1:4]
            n_v, f_v = _inertia_apply(th, k["w"], k["v"])  # spatial momentum about the origin
            T = T + 0.5 * ((n_v * k["w"]).sum(-1) + (f_v * k["v"]).sum(-1))
            V = V - (m * (k["pw"] @ g) + _mv(k["Rw"], h) @ g)
        if arm is not None:
            T = T + 0.5 * (arm * qd**2).sum(-1)
        return T, V

    def potential(self, theta, q) -> torch.Tensor:
        return self.energy(theta, q, torch.zeros_like(torch.as_tensor(q)))[1]

    # ---- physically consistent parametrisation -------------------------------------------------
    def consistent_init(self, theta0) -> tuple[torch.Tensor, dict]:
        """Unconstrained ``z`` whose :meth:`consistent_theta` is the nearest consistent point to
        ``theta0`` (pseudo-inertias projected onto SPD), and the fixed per-body scales."""
        th0 = np.asarray(theta0, dtype=np.float64)
        n, nb = self.n_dof, self.n_bodies
        z, scales = [], []
        for b in range(nb):
            J = _pseudo(th0[PARAMS_PER_BODY * b : PARAMS_PER_BODY * (b + 1)])
            w, U = np.linalg.eigh(J)
            floor = _PSEUDO_FLOOR * max(w.max(), 1e-12)
            J = (U * np.maximum(w, floor)) @ U.T
            s = np.sqrt(np.diag(J))
            L = np.linalg.cholesky(J / np.outer(s, s))
            z += [np.log(np.diag(L)), L[np.tril_indices(4, -1)]]
            scales.append(s)
        k = nb * PARAMS_PER_BODY
        for flag in (self.armature, self.friction):  # squares: start at sqrt of a positive floor
            if flag:
                vals = th0[k : k + n]
                z.append(np.sqrt(np.maximum(vals, 1e-6 * max(np.abs(vals).max(), 1e-6))))
                k += n
        ctx = {"scales": torch.as_tensor(np.stack(scales))}
        return torch.as_tensor(np.concatenate(z)), ctx

    def consistent_theta(self, z: torch.Tensor, ctx: dict) -> torch.Tensor:
        """theta ``[P]`` of the unconstrained ``z`` (see :meth:`consistent_init`)."""
        n = self.n_bodies
        zb = z[: PARAMS_PER_BODY * n].reshape(n, PARAMS_PER_BODY)
        rows, cols = np.tril_indices(4, -1)
        L = torch.diag_embed(torch.exp(zb[:, :4]))
        L = L.index_put((torch.arange(n)[:, None], torch.as_tensor(rows), torch.as_tensor(cols)), zb[:, 4:])
        s = ctx["scales"]
        J = s[:, :, None] * (L @ L.transpose(1, 2)) * s[:, None, :]  # [n, 4, 4]
        Sig = J[:, :3, :3]
        I_o = torch.diagonal(Sig, dim1=1, dim2=2).sum(-1)[:, None, None] * torch.eye(3, dtype=z.dtype) - Sig
        iu = ([0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2])
        bodies = torch.cat([J[:, 3, 3:4], J[:, :3, 3], I_o[:, iu[0], iu[1]]], -1)  # [n, 10]
        return torch.cat([bodies.reshape(-1), z[PARAMS_PER_BODY * n :] ** 2])


def _pseudo(th: np.ndarray) -> np.ndarray:
    """4x4 pseudo-inertia of one body's 10 parameters."""
    I_o = _sym(th[4:10])
    J = np.zeros((4, 4))
    J[:3, :3] = 0.5 * np.trace(I_o) * np.eye(3) - I_o
    J[:3, 3] = J[3, :3] = th[1:4]
    J[3, 3] = th[0]
    return J


def _f64(*xs):
    return tuple(x if torch.is_tensor(x) else torch.as_tensor(np.asarray(x), dtype=torch.float64) for x in xs)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a x b`` over the last axis, broadcasting the leading ones."""
    return torch.linalg.cross(*torch.broadcast_tensors(a, b))


def _mv(R: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``R v`` with broadcasting (R ``[..., 3, 3]``, v ``[..., 3]``)."""
    return (R * v[..., None, :]).sum(-1)


def _mtv(R: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``R^T v`` with broadcasting."""
    return (R * v[..., :, None]).sum(-2)


def _inertia_apply(th: torch.Tensor, w: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Spatial inertia about the origin times the motion ``(w, v)``: ``(I_o w + h x v, m v - h x w)``."""
    m, h = th[..., 0:1], th[..., 1:4]
    ixx, ixy, ixz, iyy, iyz, izz = (th[..., k] for k in range(4, 10))
    wx, wy, wz = w[..., 0], w[..., 1], w[..., 2]
    Iw = torch.stack(
        torch.broadcast_tensors(
            ixx * wx + ixy * wy + ixz * wz, ixy * wx + iyy * wy + iyz * wz, ixz * wx + iyz * wy + izz * wz
        ),
        -1,
    )
    return Iw + _cross(h, v), m * v - _cross(h, w)


# ---- reading Newton models ------------------------------------------------------------------------
def tree_from_model(
    model, name: str = "", *, armature: bool = True, friction: bool = False, damping=None
) -> KinematicTree:
    """The kinematic tree of a finalized ``newton.Model`` (a revolute, prismatic or fixed joint per body).

    Args:
        model: ``newton.Model`` (numpy copies of its arrays are taken).
        name: the system's name (for messages and the config).
        armature, friction: include those parameter blocks (see the module docstring).
        damping: ``[n]`` nominal viscous damping (theta0's friction entries; default zeros).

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
                "the sysid kinematic tree supports only REVOLUTE, PRISMATIC and FIXED joints"
            )
    nb = int(model.body_count)
    if len(set(child_b.tolist())) != len(child_b) or len(child_b) != nb:
        raise UnsupportedJointError(
            f"{name or 'model'}: every body needs exactly one joint ({nb} bodies, {len(child_b)} joints)"
        )
    # processing order: parents before children
    order, placed = [], set()
    while len(order) < len(jtype):
        progress = False
        for j in range(len(jtype)):
            if j not in order and (parent_b[j] < 0 or parent_b[j] in placed):
                order.append(j)
                placed.add(int(child_b[j]))
                progress = True
        if not progress:
            raise UnsupportedJointError(f"{name or 'model'}: the joints do not form a tree")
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
    dmp = np.zeros(n) if damping is None else np.asarray(damping, dtype=np.float64)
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
        armature_nominal=model.joint_armature.numpy().astype(np.float64)[:n],
        damping_nominal=dmp,
        armature=armature,
        friction=friction,
    )


def tree_from_system(
    name_or_path: str | Path, *, armature: bool = True, friction: bool | None = False
) -> KinematicTree:
    """The tree of a system ``sim.load_system`` knows (a registered name or a robot file).

    theta0's friction entries are the system's nominal viscous damping; ``friction=None`` adds them
    where the system has damping. Raises
    :class:`sim.errors.UnknownSystemError` for an unknown name.
    """
    import sim

    system = sim.load_system(name_or_path)
    if friction is None:
        friction = bool(system.damping.any())
    model = system.spec.build().finalize(device="cpu")
    return tree_from_model(
        model, system.name, armature=armature, friction=friction, damping=system.spec.damping
    )
