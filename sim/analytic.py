"""Hand-derived closed-form dynamics of ``pendulum2``, ``cartpole`` and ``furuta`` (numpy, float64).

Each model gives H(q), its partial derivatives dH/dq and V(q), g(q) = dV/dq in closed form; the
Coriolis vector follows from the Christoffel symbols,
``c_i = Σ_jk (∂H_ij/∂q_k - ½ ∂H_jk/∂q_i) qd_j qd_k``. Geometry and parameters are those of
:mod:`sim.robots`, in float64.

These are the independent reference of the 2-DoF robots: derived by hand, not from Newton's model
or the kinematic tree, so the tests check both Newton and :mod:`sim.rigid_body` (the robot's one
rigid-body dynamics, the emulator's plant) against them, the latter exactly when given the same
float64 constants. They also give what the tree does not: dH/dq in closed form (the data sets' Hdot
qd labels) and the ``analytic`` nominal model of the controllers.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sim import robots as R
from sim.errors import UnknownSystemError
from sim.integrate import check_batch

Array = np.ndarray


@dataclass(frozen=True)
class ClosedFormModel:
    """A :class:`sim.protocol.DynamicsModel` from closed-form H, dH/dq, V and g.

    Attributes:
        name: robot name.
        n_dof: degrees of freedom.
        H: ``q [B, n] -> [B, n, n]``.
        dH: ``q [B, n] -> [B, n, n, n]`` with ``dH[b, i, j, k] = ∂H_ij / ∂q_k``.
        V: ``q -> [B]`` potential energy (J).
        g: ``q -> [B, n]`` = dV/dq.
        damping: ``[n]`` viscous damping, included in forward/inverse.
    """

    name: str
    n_dof: int
    H: Callable[[Array], Array]
    dH: Callable[[Array], Array]
    V: Callable[[Array], Array]
    g: Callable[[Array], Array]
    damping: Array

    def mass_matrix(self, q: Array) -> Array:
        return self.H(check_batch("q", q, self.n_dof))

    def gravity(self, q: Array) -> Array:
        return self.g(check_batch("q", q, self.n_dof))

    def coriolis(self, q: Array, qd: Array) -> Array:
        q, qd = check_batch("q", q, self.n_dof), check_batch("qd", qd, self.n_dof, like=q)
        d = self.dH(q)
        christoffel = d - 0.5 * np.transpose(d, (0, 3, 1, 2))  # [b, i, j, k]
        return np.einsum("bijk,bj,bk->bi", christoffel, qd, qd)

    def forward(self, q: Array, qd: Array, tau: Array) -> Array:
        tau = check_batch("tau", tau, self.n_dof, like=np.asarray(q))
        rhs = tau - self.coriolis(q, qd) - self.gravity(q) - np.asarray(qd) * self.damping
        return np.linalg.solve(self.mass_matrix(q), rhs[..., None])[..., 0]

    def inverse(self, q: Array, qd: Array, qdd: Array) -> Array:
        qdd = check_batch("qdd", qdd, self.n_dof, like=np.asarray(q))
        h = self.mass_matrix(q)
        return (
            np.einsum("bij,bj->bi", h, qdd)
            + self.coriolis(q, qd)
            + self.gravity(q)
            + np.asarray(qd) * self.damping
        )

    def energy(self, q: Array, qd: Array) -> tuple[Array, Array]:
        q, qd = check_batch("q", q, self.n_dof), check_batch("qd", qd, self.n_dof, like=q)
        return 0.5 * np.einsum("bi,bij,bj->b", qd, self.H(q), qd), self.V(q)


def _sym2(h11: Array, h12: Array, h22: Array) -> Array:
    return np.stack([np.stack([h11, h12], -1), np.stack([h12, h22], -1)], -2)


def _dH_wrt_q2(d11: Array, d12: Array, d22: Array) -> Array:
    """dH [B, 2, 2, 2] for a 2-DoF H that depends on q2 only."""
    out = np.zeros(d11.shape + (2, 2, 2))
    out[..., :, :, 1] = _sym2(d11, d12, d22)
    return out


def _pendulum2() -> tuple:
    a, b, d = 1.372729, 0.517615, 0.517615  # H11 = a + cos q2, H12 = b + 0.5 cos q2, H22 = d
    k1, k2 = 2.625, 1.5  # V = k1 sin q1 + k2 sin(q1 + q2)

    def H(q):
        c2 = np.cos(q[:, 1])
        return _sym2(a + c2, b + 0.5 * c2, np.full_like(c2, d))

    def dH(q):
        s2 = np.sin(q[:, 1])
        return _dH_wrt_q2(-s2, -0.5 * s2, np.zeros_like(s2))

    def V(q):
        return k1 * np.sin(q[:, 0]) + k2 * np.sin(q[:, 0] + q[:, 1])

    def g(q):
        c12 = np.cos(q[:, 0] + q[:, 1])
        return np.stack([k1 * np.cos(q[:, 0]) + k2 * c12, k2 * c12], -1)

    return H, dH, V, g


def _cartpole() -> tuple:
    M, m, l, J, grav = R.CP_EQ_MASS, R.CP_POLE_MASS, R.CP_POLE_HALF, R.CP_POLE_INERTIA, R.CP_GRAVITY

    def H(q):
        ct = np.cos(q[:, 1])
        return _sym2(np.full_like(ct, M + m), m * l * ct, np.full_like(ct, J + m * l * l))

    def dH(q):
        st = np.sin(q[:, 1])
        z = np.zeros_like(st)
        return _dH_wrt_q2(z, -m * l * st, z)

    def V(q):
        return -m * grav * l * np.cos(q[:, 1])

    def g(q):
        return np.stack([np.zeros(q.shape[0]), m * grav * l * np.sin(q[:, 1])], -1)

    return H, dH, V, g


def _furuta() -> tuple:
    Jr, Lr = R.FU_ARM_INERTIA, R.FU_ARM_LENGTH
    mp, lp, Jp, grav = R.FU_PEND_MASS, R.FU_PEND_LENGTH / 2.0, R.FU_PEND_INERTIA, R.FU_GRAVITY
    Ia = R.FU_PEND_AXIAL  # pendulum inertia about its own axis
    pend = mp * lp * lp + Jp  # pendulum inertia about its pivot (kg·m²)

    def H(q):
        sa, ca = np.sin(q[:, 1]), np.cos(q[:, 1])
        h11 = Jr + mp * Lr * Lr + pend * sa * sa + Ia * ca * ca
        return _sym2(h11, mp * Lr * lp * ca, np.full_like(sa, pend))

    def dH(q):
        sa, ca = np.sin(q[:, 1]), np.cos(q[:, 1])
        return _dH_wrt_q2(2.0 * (pend - Ia) * sa * ca, -mp * Lr * lp * sa, np.zeros_like(sa))

    def V(q):
        return -mp * grav * lp * np.cos(q[:, 1])

    def g(q):
        return np.stack([np.zeros(q.shape[0]), mp * grav * lp * np.sin(q[:, 1])], -1)

    return H, dH, V, g


_BUILDERS = {"pendulum2": _pendulum2, "cartpole": _cartpole, "furuta": _furuta}


def analytic_model(name: str, damping: bool = True) -> ClosedFormModel | None:
    """The closed-form model of a registered robot, or None where there is none (``wam4``)."""
    if name not in R.ROBOTS:
        raise UnknownSystemError(f"unknown system {name!r}; known systems: {', '.join(sorted(R.ROBOTS))}")
    if name not in _BUILDERS:
        return None
    spec = R.ROBOTS[name]
    H, dH, V, g = _BUILDERS[name]()
    damp = spec.damping.copy() if damping else np.zeros(spec.n_dof)
    return ClosedFormModel(name=name, n_dof=spec.n_dof, H=H, dH=dH, V=V, g=g, damping=damp)
