"""``sysid``: data-driven system identification, tau = A(q, qd, qdd) theta (paper Sec. 5.1.2).

The regressor is computed generically from a rigid-body chain description by linearity: inverse
dynamics is linear and homogeneous in each link's inertial parameters, so column k of ``A`` is the
inverse dynamics evaluated with ``theta = e_k`` (no hand-derived features).

Kinematics supported: a planar serial chain of revolute joints (:class:`PlanarChain`; link lengths
``lengths [n]`` in m, gravity ``gravity`` in m/s^2 along -y of the plane, angles from the x axis, each
joint angle relative to the previous link). Per link the parameters are
``[m, m c_x, m c_y, I_o]`` (kg, kg m, kg m, kg m^2; first moment in the link frame, inertia about
the joint axis), plus optionally one viscous coefficient per joint (N m s/rad).
:func:`pendulum2_chain` gives the chain and nominal parameters that reproduce the paper's 2-link data
(``/work/shared/data/README.md``: H11 = 1.372729 + cos q2, ...). Other robots (Newton models of the
cart-pole, Furuta, WAM) are not covered yet.

Fits:
- :meth:`SystemIdentification.fit_ridge`: ``theta* = theta0 + (A^T A + lambda^2 I)^-1 A^T (tau - A theta0)``
  (closed form, the paper's prior toward nominal parameters).
- :meth:`SystemIdentification.fit_consistent`: physically consistent parameters (m = exp(a) > 0,
  I_c = exp(b) > 0, I_o = I_c + m |c|^2 by the parallel-axis theorem, viscous d = z^2 >= 0) by L-BFGS on
  the same objective.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from learners.models.base import StackedModel
from learners.nets import small_eigvalsh, small_solve

PARAMS_PER_LINK = 4


@dataclass(frozen=True)
class PlanarChain:
    lengths: tuple[float, ...]
    gravity: float = 9.81
    friction: bool = False  # add a viscous coefficient per joint

    @property
    def n_dof(self) -> int:
        return len(self.lengths)

    @property
    def n_params(self) -> int:
        return PARAMS_PER_LINK * self.n_dof + (self.n_dof if self.friction else 0)


def pendulum2_chain(friction: bool = False) -> tuple[PlanarChain, np.ndarray]:
    """The paper's 2-link pendulum: chain (l1 = 1 m, g = 3 m/s^2) and theta0 reproducing its H and V.

    Only identifiable combinations are fixed by the data (README): m2 l1 lc2 = 0.5, I2o = 0.517615,
    I1o + m2 l1^2 = 0.855114, g (m1 lc1 + m2 l1) = 2.625, g m2 lc2 = 1.5.
    """
    chain = PlanarChain(lengths=(1.0, 1.0), gravity=3.0, friction=friction)
    theta = [1.0, 0.375, 0.0, 0.355114, 0.5, 0.5, 0.0, 0.517615] + ([0.0, 0.0] if friction else [])
    return chain, np.asarray(theta)


def _perp(v: torch.Tensor) -> torch.Tensor:
    return torch.stack([-v[..., 1], v[..., 0]], -1)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _rot(phi: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(phi), torch.sin(phi)
    return torch.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def planar_inverse_dynamics(chain: PlanarChain, theta, q, qd, qdd) -> torch.Tensor:
    """Recursive Newton-Euler for a planar chain. theta [..., P] broadcast against q/qd/qdd [..., n].

    Returns tau [..., n] (N m); linear and homogeneous in theta.
    """
    n = chain.n_dof
    shape = torch.broadcast_shapes(theta.shape[:-1], q.shape[:-1])
    zero = q.new_zeros(shape)
    a = torch.stack([zero, zero + chain.gravity], -1)  # base acceleration = -gravity (y up)
    omega, alpha, phi = zero, zero, zero
    F, N, r_next = [], [], []
    for i in range(n):
        if i > 0:
            r = _rot(phi, torch.stack([zero + chain.lengths[i - 1], zero], -1))
            a = a + alpha[..., None] * _perp(r) - (omega**2)[..., None] * r
        omega = omega + qd[..., i]
        alpha = alpha + qdd[..., i]
        phi = phi + q[..., i]
        th = theta[..., PARAMS_PER_LINK * i : PARAMS_PER_LINK * (i + 1)]
        m, h_local, I_o = th[..., 0], th[..., 1:3], th[..., 3]
        h = _rot(phi, h_local.expand(*shape, 2))
        F.append(m[..., None] * a + alpha[..., None] * _perp(h) - (omega**2)[..., None] * h)
        N.append(I_o * alpha + _cross(h, a))
        r_next.append(_rot(phi, torch.stack([zero + chain.lengths[i], zero], -1)))
    tau = [None] * n
    f = torch.zeros_like(F[0])
    nz = torch.zeros_like(N[0])
    for i in reversed(range(n)):
        nz = N[i] + nz + (_cross(r_next[i], f) if i < n - 1 else 0.0)
        f = F[i] + f
        tau[i] = nz
    tau = torch.stack(tau, -1)
    if chain.friction:
        tau = tau + theta[..., PARAMS_PER_LINK * n :] * qd
    return tau


def regressor(chain: PlanarChain, q, qd, qdd) -> np.ndarray:
    """A(q, qd, qdd) [B, n, P] with tau = A theta, column k = inverse dynamics at theta = e_k."""
    q, qd, qdd = (torch.as_tensor(np.asarray(x), dtype=torch.float64) for x in (q, qd, qdd))
    eye = torch.eye(chain.n_params, dtype=torch.float64)
    cols = planar_inverse_dynamics(chain, eye[:, None, :], q[None], qd[None], qdd[None])  # [P,B,n]
    return cols.permute(1, 2, 0).numpy()


class SystemIdentification(StackedModel):
    """Linear-in-parameters rigid-body model; ``theta [S, P]`` (a copy per seed, fits are deterministic
    unless the seeds get different data)."""

    name = "sysid"
    coords = "qd"

    def __init__(
        self,
        chain: PlanarChain,
        theta0: Sequence[float],
        seeds: Sequence[int] = (0,),
        dtype: torch.dtype = torch.float64,
        ridge: float = 1e-6,
        consistent: bool = False,
    ):
        super().__init__(chain.n_dof, seeds, dtype)
        self.chain = chain
        theta0 = torch.as_tensor(np.asarray(theta0, dtype=np.float64), dtype=dtype)
        if theta0.shape != (chain.n_params,):
            raise ValueError(f"theta0 must have {chain.n_params} entries, got {tuple(theta0.shape)}")
        self.register_buffer("theta0", theta0)
        self.register_buffer("theta", theta0.expand(self.S, -1).clone())
        self.ridge = float(ridge)
        self.consistent = bool(consistent)
        self.config = dict(
            ridge=ridge, consistent=consistent, lengths=list(chain.lengths), gravity=chain.gravity
        )

    # ---- fits ------------------------------------------------------------------------------
    def fit_ridge(self, q, qd, qdd, tau, ridge: float | None = None) -> np.ndarray:
        """Closed-form ridge regression toward theta0; sets and returns theta [P]."""
        lam = self.ridge if ridge is None else float(ridge)
        A = regressor(self.chain, q, qd, qdd).reshape(-1, self.chain.n_params)
        y = np.asarray(tau, dtype=np.float64).reshape(-1)
        th0 = self.theta0.numpy()
        lhs = A.T @ A + lam**2 * np.eye(A.shape[1])
        theta = th0 + np.linalg.solve(lhs, A.T @ (y - A @ th0))
        self.theta.copy_(torch.as_tensor(theta, dtype=self.dtype).expand(self.S, -1))
        return theta

    def _consistent_theta(self, z: torch.Tensor) -> torch.Tensor:
        n = self.chain.n_dof
        parts = []
        for i in range(n):
            a, cx, cy, b = z[4 * i : 4 * i + 4]
            m = torch.exp(a)
            parts += [m, m * cx, m * cy, torch.exp(b) + m * (cx**2 + cy**2)]
        if self.chain.friction:
            parts += list(z[4 * n :] ** 2)
        return torch.stack(parts)

    def fit_consistent(
        self, q, qd, qdd, tau, iterations: int = 200, ridge: float | None = None
    ) -> np.ndarray:
        """Physically consistent fit (positive masses and inertias, parallel-axis theorem) by L-BFGS."""
        lam = self.ridge if ridge is None else float(ridge)
        A = torch.as_tensor(regressor(self.chain, q, qd, qdd).reshape(-1, self.chain.n_params))
        y = torch.as_tensor(np.asarray(tau, dtype=np.float64).reshape(-1))
        n = self.chain.n_dof
        th0 = self.theta0.to(torch.float64)
        z0 = []
        for i in range(n):
            m, hx, hy, io = (float(v) for v in th0[4 * i : 4 * i + 4])
            m = max(m, 1e-6)
            cx, cy = hx / m, hy / m
            z0 += [np.log(m), cx, cy, np.log(max(io - m * (cx**2 + cy**2), 1e-3))]
        if self.chain.friction:
            z0 += list(np.sqrt(np.maximum(th0[4 * n :].numpy(), 1e-2)))
        z = torch.tensor(z0, dtype=torch.float64, requires_grad=True)
        opt = torch.optim.LBFGS(
            [z],
            lr=1.0,
            max_iter=iterations,
            tolerance_grad=1e-14,
            tolerance_change=1e-16,
            line_search_fn="strong_wolfe",
        )
        scale = 1.0 / max(float(y.var()), 1e-12) / len(y)

        def closure():
            opt.zero_grad()
            th = self._consistent_theta(z)
            loss = scale * (((A @ th - y) ** 2).sum() + lam**2 * ((th - th0) ** 2).sum())
            loss.backward()
            return loss

        for _ in range(5):
            opt.step(closure)
        theta = self._consistent_theta(z).detach()
        self.theta.copy_(theta.to(self.dtype).expand(self.S, -1))
        return theta.numpy()

    def fit(self, arrays: dict[str, np.ndarray]) -> np.ndarray:
        args = (arrays["q"], arrays["qd"], arrays["qdd"], arrays["tau"])
        return self.fit_consistent(*args) if self.consistent else self.fit_ridge(*args)

    # ---- dynamics ---------------------------------------------------------------------------
    def _id(self, q, qd, qdd):
        q, qd, qdd = self._t(q), self._t(qd), self._t(qdd)
        return planar_inverse_dynamics(self.chain, self.theta[:, None, :], q, qd, qdd)

    def inverse_t(self, q, qd, qdd):
        return self._id(q, qd, qdd)

    def forward_t(self, q, qd, tau):
        q, qd, tau = self._t(q), self._t(qd), self._t(tau)
        H = self.mass_matrix_t(q)
        rhs = tau - self._id(q, qd, torch.zeros_like(q))
        eig = small_eigvalsh(H)
        valid = eig[..., 0] > 0
        eye = torch.eye(self.n_dof, dtype=q.dtype)
        qdd = small_solve(torch.where(valid[..., None, None], H, eye), rhs)
        return torch.where(valid[..., None], qdd, torch.full_like(qdd, float("nan"))), valid

    def energy_t(self, q, qd):
        """T = 1/2 qd^T H qd; V from integrating the chain's gravity (planar: sum of h_i . g-height)."""
        q, qd = self._t(q), self._t(qd)
        H = self.mass_matrix_t(q)
        T = 0.5 * torch.einsum("sbi,sbij,sbj->sb", qd, H, qd)
        # V = g * sum_i (m_i y_origin_i + h_i,y in world)
        n = self.n_dof
        th = self.theta[:, None, :]
        phi = torch.zeros_like(q[..., 0])
        y0 = torch.zeros_like(phi)
        V = torch.zeros_like(phi)
        for i in range(n):
            phi = phi + q[..., i]
            m, hx, hy = th[..., 4 * i], th[..., 4 * i + 1], th[..., 4 * i + 2]
            V = V + self.chain.gravity * (m * y0 + torch.sin(phi) * hx + torch.cos(phi) * hy)
            y0 = y0 + self.chain.lengths[i] * torch.sin(phi)
        return T, V
