"""Hand-derived closed-form dynamics of ``pendulum2``, ``cartpole`` and ``furuta`` (numpy, float64).

Each robot is one function of its joint angles, :data:`Entries`: the entries of H(q), of dH/dq_2 (H
depends on q_2 only in all three) and V(q), g(q) = dV/dq, written elementwise so that the same code
runs on arrays (a batch) and on floats (a controller's one state) with the same bits. The Coriolis
vector follows from the Christoffel symbols, ``c_i = Σ_jk (∂H_ij/∂q_k - ½ ∂H_jk/∂q_i) qd_j qd_k``,
which with ``D = ∂H/∂q_2`` is ``c_1 = (D_11 qd_1 + D_12 qd_2) qd_2``, ``c_2 = ½ (D_22 qd_2² - D_11
qd_1²)``. Geometry and parameters are those of :mod:`sim.robots`, in float64.

These are the independent reference of the 2-DoF robots: derived by hand, not from Newton's model
or the kinematic tree, so the tests check both Newton and :mod:`sim.rigid_body` (the robot's one
rigid-body dynamics, the emulator's plant) against them, the latter exactly when given the same
float64 constants. They also give what the tree does not: dH/dq in closed form (the data sets' Hdot
qd labels) and the ``analytic`` nominal model of the controllers.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from sim import robots as R
from sim.errors import UnknownSystemError
from sim.integrate import check_batch
from sim.protocol import kinetic_energy_at, kinetic_energy_batch

Array = np.ndarray


class Entries(NamedTuple):
    """H's entries, ``D = ∂H/∂q_2``'s entries, V and g at q (floats, or arrays of one shape)."""

    h11: Any
    h12: Any
    h22: Any
    d11: Any
    d12: Any
    d22: Any
    v: Any
    g1: Any
    g2: Any


def _sin(x: float) -> float:
    """numpy's sine of one float as a float: the bits of the array path (numpy's SIMD sine and
    libm's differ in the last place for some arguments)."""
    return float(np.sin(x))


def _cos(x: float) -> float:
    return float(np.cos(x))


def _coriolis_entries(e: Entries, qd1, qd2) -> tuple[Any, Any]:
    """``(c_1, c_2)`` of an H that depends on q_2 only (module docstring), elementwise."""
    return (e.d11 * qd1 + e.d12 * qd2) * qd2, 0.5 * (e.d22 * qd2 * qd2 - e.d11 * qd1 * qd1)


def _bias_entries(e: Entries, qd1, qd2, damping: list[float]) -> tuple[Any, Any]:
    """``b = c + g + D qd`` (the inverse at qdd = 0, in its order of operations), elementwise."""
    c1, c2 = _coriolis_entries(e, qd1, qd2)
    return c1 + e.g1 + qd1 * damping[0], c2 + e.g2 + qd2 * damping[1]


def _sym2(h11: Array, h12: Array, h22: Array) -> Array:
    h11, h12, h22 = np.broadcast_arrays(h11, h12, h22)
    return np.stack([np.stack([h11, h12], -1), np.stack([h12, h22], -1)], -2)


@dataclass(frozen=True)
class ClosedFormModel:
    """A :class:`sim.protocol.DynamicsModel` from the closed-form entries of a 2-DoF robot.

    Attributes:
        name: robot name.
        n_dof: degrees of freedom (2).
        entries: ``(q_1, q_2, sin, cos) -> Entries`` elementwise (arrays or floats).
        damping: ``[n]`` viscous damping, included in forward/inverse.
    """

    name: str
    n_dof: int
    entries: Callable[..., Entries]
    damping: Array

    def _at(self, q: Array) -> Entries:
        return self.entries(q[:, 0], q[:, 1], np.sin, np.cos)

    def H(self, q: Array) -> Array:
        """``[B, n, n]`` at checked ``q [B, n]``."""
        e = self._at(q)
        return _sym2(e.h11, e.h12, e.h22)

    def dH(self, q: Array) -> Array:
        """``[B, n, n, n]`` with ``dH[b, i, j, k] = ∂H_ij / ∂q_k``."""
        e = self._at(q)
        out = np.zeros((q.shape[0], 2, 2, 2))
        out[..., :, :, 1] = _sym2(e.d11, e.d12, e.d22)
        return out

    def V(self, q: Array) -> Array:
        """Potential energy ``[B]`` (J)."""
        return np.broadcast_to(self._at(q).v, q.shape[:1]).copy()

    def g(self, q: Array) -> Array:
        """``dV/dq [B, n]``."""
        e = self._at(q)
        return np.stack(np.broadcast_arrays(e.g1, e.g2), -1)

    def mass_matrix(self, q: Array) -> Array:
        return self.H(check_batch("q", q, self.n_dof))

    def gravity(self, q: Array) -> Array:
        return self.g(check_batch("q", q, self.n_dof))

    def coriolis(self, q: Array, qd: Array) -> Array:
        q, qd = check_batch("q", q, self.n_dof), check_batch("qd", qd, self.n_dof, like=q)
        return np.stack(np.broadcast_arrays(*_coriolis_entries(self._at(q), qd[:, 0], qd[:, 1])), -1)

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
        """``(T = 1/2 qd^T H qd, V)`` ``[B]`` each (T by :func:`sim.protocol.kinetic_energy_batch`)."""
        q, qd = check_batch("q", q, self.n_dof), check_batch("qd", qd, self.n_dof, like=q)
        return kinetic_energy_batch(self.H(q), qd), self.V(q)

    def terms_batch(self, q: Array, qd: Array, qd_energy: Array) -> tuple[Array, Array, Array, Array]:
        """:func:`sim.protocol.batched_terms` from one evaluation of the entries: ``(H [B, n, n],
        b = c + g + D qd [B, n], T(q, qd_energy) [B], V [B])``, the inverse model ``tau = H qdd + b``
        (b as :meth:`inverse` at qdd = 0, operation for operation)."""
        q = check_batch("q", q, self.n_dof)
        qd = check_batch("qd", qd, self.n_dof, like=q)
        qe = check_batch("qd_energy", qd_energy, self.n_dof, like=q)
        e = self._at(q)
        b = np.stack(np.broadcast_arrays(*_bias_entries(e, qd[:, 0], qd[:, 1], self.damping.tolist())), -1)
        h = _sym2(e.h11, e.h12, e.h22)
        return h, b, kinetic_energy_batch(h, qe), np.broadcast_to(e.v, q.shape[:1]).copy()

    def terms_at(
        self, q: list[float], qd: list[float], qd_energy: list[float]
    ) -> tuple[list[list[float]], list[float], float, float]:
        """:func:`sim.protocol.terms_at`: :meth:`terms_batch` at one state on floats (a controller's
        tick: no numpy per operation), with the same bits."""
        e = self.entries(q[0], q[1], _sin, _cos)
        h = [[float(e.h11), float(e.h12)], [float(e.h12), float(e.h22)]]
        b = [float(x) for x in _bias_entries(e, qd[0], qd[1], self.damping.tolist())]
        return h, b, kinetic_energy_at(h, qd_energy), float(e.v)


def _pendulum2(q1, q2, sin, cos) -> Entries:
    a, b, d = 1.372729, 0.517615, 0.517615  # H11 = a + cos q2, H12 = b + 0.5 cos q2, H22 = d
    k1, k2 = 2.625, 1.5  # V = k1 sin q1 + k2 sin(q1 + q2)
    c2, s2, c12 = cos(q2), sin(q2), cos(q1 + q2)
    return Entries(
        a + c2, b + 0.5 * c2, d, -s2, -0.5 * s2, 0.0,
        k1 * sin(q1) + k2 * sin(q1 + q2), k1 * cos(q1) + k2 * c12, k2 * c12,
    )  # fmt: skip


def _cartpole(q1, q2, sin, cos) -> Entries:
    M, m, l, J, grav = R.CP_EQ_MASS, R.CP_POLE_MASS, R.CP_POLE_HALF, R.CP_POLE_INERTIA, R.CP_GRAVITY
    ct, st = cos(q2), sin(q2)
    return Entries(
        M + m, m * l * ct, J + m * l * l, 0.0, -m * l * st, 0.0, -m * grav * l * ct, 0.0, m * grav * l * st
    )


def _furuta(q1, q2, sin, cos) -> Entries:
    Jr, Lr = R.FU_ARM_INERTIA, R.FU_ARM_LENGTH
    mp, lp, Jp, grav = R.FU_PEND_MASS, R.FU_PEND_LENGTH / 2.0, R.FU_PEND_INERTIA, R.FU_GRAVITY
    Ia = R.FU_PEND_AXIAL  # pendulum inertia about its own axis
    pend = mp * lp * lp + Jp  # pendulum inertia about its pivot (kg·m²)
    sa, ca = sin(q2), cos(q2)
    return Entries(
        Jr + mp * Lr * Lr + pend * sa * sa + Ia * ca * ca, mp * Lr * lp * ca, pend,
        2.0 * (pend - Ia) * sa * ca, -mp * Lr * lp * sa, 0.0,
        -mp * grav * lp * ca, 0.0, mp * grav * lp * sa,
    )  # fmt: skip


_ENTRIES = {"pendulum2": _pendulum2, "cartpole": _cartpole, "furuta": _furuta}


def analytic_model(name: str, damping: bool = True) -> ClosedFormModel | None:
    """The closed-form model of a registered robot, or None where there is none (``wam4``)."""
    if name not in R.ROBOTS:
        raise UnknownSystemError(f"unknown system {name!r}; known systems: {', '.join(sorted(R.ROBOTS))}")
    if name not in _ENTRIES:
        return None
    spec = R.ROBOTS[name]
    damp = spec.damping.copy() if damping else np.zeros(spec.n_dof)
    return ClosedFormModel(name=name, n_dof=spec.n_dof, entries=_ENTRIES[name], damping=damp)
