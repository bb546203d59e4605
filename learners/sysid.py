"""``sysid``: data-driven system identification, tau = A(q, qd, qdd) theta (paper Sec. 5.1.2).

The regressor is computed generically from a rigid-body chain description by linearity: inverse
dynamics is linear and homogeneous in each link's inertial parameters, so column k of ``A`` is the
inverse dynamics evaluated with ``theta = e_k`` (no hand-derived features).

Descriptions (anything with the interface of :class:`SystemIdentification`):
- a planar serial chain of revolute joints (:class:`PlanarChain`; link lengths ``lengths [n]`` in m,
  gravity ``gravity`` in m/s^2 along -y of the plane, angles from the x axis, each joint angle relative
  to the previous link). Per link the parameters are ``[m, m c_x, m c_y, I_o]`` (kg, kg m, kg m, kg m^2;
  first moment in the link frame, inertia about the joint axis), plus optionally one viscous
  coefficient per joint (N m s/rad). :func:`pendulum2_chain` gives the chain and nominal parameters that
  reproduce the paper's 2-link data (``/work/shared/data/README.md``: H11 = 1.372729 + cos q2, ...).
- a kinematic tree read from a Newton model (:class:`learners.sysid_tree.TreeRegressor` on
  :mod:`sim.kinematic_tree`: revolute/prismatic/fixed joints, 10 parameters per body, armature,
  viscous and Coulomb friction per joint; the regressor is sim's rigid-body one), for the cart-pole,
  Furuta pendulum, WAM and any robot file ``sim.load_system`` reads; theta0 = the model's nominal
  parameters. Its fitted model's numpy view (``dynamics(k)``) is sim's rigid-body model plus the
  Coulomb term (fast enough for the 2 ms control loop).

Fits (rows optionally weighted per joint, ``joint_weights``: ``"std"`` = 1 / std of the joint's torque
in the fitted data, floored at :data:`JOINT_STD_FLOOR` of the largest, or fixed weights ``[n]``):
- :meth:`SystemIdentification.fit_ridge`: ``theta* = theta0 + (A^T A + lambda^2 I)^-1 A^T (tau - A theta0)``
  (closed form, the paper's prior toward nominal parameters).
- :meth:`SystemIdentification.fit_consistent`: physically consistent parameters by L-BFGS on the same
  objective (reduced to a P x P system by a QR of A), best of two starts (the consistent points
  nearest theta0 and nearest the ridge solution). Planar: m = exp(a) > 0, I_c = exp(b) > 0,
  I_o = I_c + m |c|^2 (parallel-axis theorem), viscous d = z^2 >= 0; tree: log-Cholesky
  pseudo-inertia per body (m > 0, COM inertia SPD with the triangle inequalities), armature and
  friction z^2 >= 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from learners.errors import ConfigError
from learners.models.base import StackedModel
from learners.nets import small_eigvalsh, small_solve

PARAMS_PER_LINK = 4
JOINT_STD_FLOOR = 1e-2  # "std" joint weights: a joint's torque std floored at this fraction of the largest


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

    # ---- the description interface used by SystemIdentification (shared with KinematicTree) ----
    def config(self) -> dict:
        return dict(lengths=list(self.lengths), gravity=self.gravity)

    def inverse_dynamics(self, theta, q, qd, qdd) -> torch.Tensor:
        return planar_inverse_dynamics(self, theta, q, qd, qdd)

    def regressor(self, q, qd, qdd) -> np.ndarray:
        return regressor(self, q, qd, qdd)

    def potential(self, theta: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """V (J) = g * sum_i (m_i y_origin_i + h_i,y in world); theta ``[..., P]``, q ``[..., n]``."""
        phi = torch.zeros_like(q[..., 0])
        y0 = torch.zeros_like(phi)
        V = torch.zeros_like(phi)
        for i in range(self.n_dof):
            phi = phi + q[..., i]
            m, hx, hy = theta[..., 4 * i], theta[..., 4 * i + 1], theta[..., 4 * i + 2]
            V = V + self.gravity * (m * y0 + torch.sin(phi) * hx + torch.cos(phi) * hy)
            y0 = y0 + self.lengths[i] * torch.sin(phi)
        return V

    def consistent_init(self, theta0) -> tuple[torch.Tensor, dict]:
        """Unconstrained z of :meth:`consistent_theta` near theta0 (m = exp(a), I_c = exp(b))."""
        th0 = np.asarray(theta0, dtype=np.float64)
        n = self.n_dof
        z0 = []
        for i in range(n):
            m, hx, hy, io = (float(v) for v in th0[4 * i : 4 * i + 4])
            m = max(m, 1e-6)
            cx, cy = hx / m, hy / m
            z0 += [np.log(m), cx, cy, np.log(max(io - m * (cx**2 + cy**2), 1e-3))]
        if self.friction:
            z0 += list(np.sqrt(np.maximum(th0[4 * n :], 1e-2)))
        return torch.tensor(z0, dtype=torch.float64), {}

    def consistent_theta(self, z: torch.Tensor, ctx: dict) -> torch.Tensor:
        n = self.n_dof
        parts = []
        for i in range(n):
            a, cx, cy, b = z[4 * i : 4 * i + 4]
            m = torch.exp(a)
            parts += [m, m * cx, m * cy, torch.exp(b) + m * (cx**2 + cy**2)]
        if self.friction:
            parts += list(z[4 * n :] ** 2)
        return torch.stack(parts)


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
    unless the seeds get different data).

    ``description`` is a :class:`PlanarChain` or a :class:`learners.sysid_tree.TreeRegressor`: anything
    with ``n_dof``, ``n_params``, ``config()``, ``inverse_dynamics(theta, q, qd, qdd)`` (torch, linear in
    theta, theta ``[..., P]`` broadcast against ``[..., n]``), ``regressor(q, qd, qdd) -> [B, n, P]``,
    ``potential(theta, q)`` and the consistent parametrisation ``consistent_init(theta0) -> (z0, ctx)``,
    ``consistent_theta(z, ctx) -> theta``; optionally ``dynamics(theta) -> DynamicsModel``, the fast
    numpy view that :meth:`dynamics` returns for one seed.

    ``joint_weights``: ``None`` (every torque row alike), ``"std"`` or fixed weights ``[n]`` (module
    docstring).
    """

    name = "sysid"
    coords = "qd"

    def __init__(
        self,
        description,
        theta0: Sequence[float],
        seeds: Sequence[int] = (0,),
        dtype: torch.dtype = torch.float64,
        ridge: float = 1e-6,
        consistent: bool = False,
        joint_weights: str | Sequence[float] | None = None,
    ):
        super().__init__(description.n_dof, seeds, dtype)
        self.description = description
        self.chain = description  # former name, kept for callers
        P = description.n_params
        theta0 = torch.as_tensor(np.asarray(theta0, dtype=np.float64), dtype=dtype)
        if theta0.shape != (P,):
            raise ValueError(f"theta0 must have {P} entries, got {tuple(theta0.shape)}")
        self.register_buffer("theta0", theta0)
        self.register_buffer("theta", theta0.expand(self.S, -1).clone())
        self.ridge = float(ridge)
        self.consistent = bool(consistent)
        if isinstance(joint_weights, str) and joint_weights != "std":
            raise ConfigError(f"joint_weights must be None, 'std' or [n] weights, got {joint_weights!r}")
        if joint_weights is not None and not isinstance(joint_weights, str):
            joint_weights = [float(w) for w in joint_weights]
            if len(joint_weights) != self.n_dof or not all(w > 0 for w in joint_weights):
                raise ConfigError(f"joint_weights must be {self.n_dof} positive numbers, got {joint_weights}")
        self.joint_weights = joint_weights
        self.config = dict(
            ridge=ridge, consistent=consistent, joint_weights=joint_weights, **description.config()
        )

    # ---- fits ------------------------------------------------------------------------------
    def _weights(self, tau: np.ndarray) -> np.ndarray:
        """Per-joint row weights ``[n]`` for the torques ``tau [B, n]``."""
        if self.joint_weights is None:
            return np.ones(self.n_dof)
        if self.joint_weights == "std":
            std = np.std(tau, axis=0)
            return 1.0 / np.maximum(std, JOINT_STD_FLOOR * max(float(std.max()), 1e-300))
        return np.asarray(self.joint_weights, dtype=np.float64)

    def _weighted(self, q, qd, qdd, tau) -> tuple[np.ndarray, np.ndarray]:
        """The regressor ``[B n, P]`` and the torques ``[B n]``, rows weighted per joint."""
        tau = np.asarray(tau, dtype=np.float64)
        w = self._weights(tau.reshape(-1, self.n_dof))
        A = self.description.regressor(q, qd, qdd) * w[:, None]
        return A.reshape(-1, self.description.n_params), (tau * w).reshape(-1)

    def fit_ridge(self, q, qd, qdd, tau, ridge: float | None = None) -> np.ndarray:
        """Ridge regression toward theta0, ``theta0 + (A^T A + lambda^2 I)^-1 A^T (tau - A theta0)``,
        solved as the equivalent stacked least-squares problem ``[A; lambda I] d = [tau - A theta0; 0]``
        (SVD; better conditioned than the normal equations), rows weighted per joint; sets and returns
        theta [P]."""
        lam = self.ridge if ridge is None else float(ridge)
        A, y = self._weighted(q, qd, qdd, tau)
        theta = self._ridge_solve(A, y, lam)
        self.theta.copy_(torch.as_tensor(theta, dtype=self.dtype).expand(self.S, -1))
        return theta

    def _ridge_solve(self, A: np.ndarray, y: np.ndarray, lam: float) -> np.ndarray:
        th0 = self.theta0.double().numpy()
        P = A.shape[1]
        lhs = np.concatenate([A, lam * np.eye(P)])
        rhs = np.concatenate([y - A @ th0, np.zeros(P)])
        return th0 + np.linalg.lstsq(lhs, rhs, rcond=None)[0]

    def fit_consistent(
        self,
        q,
        qd,
        qdd,
        tau,
        iterations: int = 200,
        ridge: float | None = None,
        starts: Sequence[str] = ("prior", "ridge"),
    ) -> np.ndarray:
        """Physically consistent fit by L-BFGS on the ridge objective over the description's
        unconstrained parametrisation (planar: m = exp(a), I_c = exp(b), parallel-axis theorem;
        tree: log-Cholesky pseudo-inertias).

        One L-BFGS run per entry of ``starts``, from the consistent point nearest theta0 (``"prior"``)
        or nearest the ridge solution (``"ridge"``); the lowest objective wins. Neither start is
        better on every system (the objective is flat along unidentifiable parameter combinations).
        """
        lam = self.ridge if ridge is None else float(ridge)
        desc = self.description
        A, y = self._weighted(q, qd, qdd, tau)
        scale = 1.0 / max(float(y.var()), 1e-12) / len(y)
        # |A th - y|^2 = |R th - Q^T y|^2 + const (A = QR): the objective on a P x P system
        Q, R = np.linalg.qr(A)
        R, yr = torch.as_tensor(R), torch.as_tensor(Q.T @ y)
        th0 = self.theta0.to(torch.float64)

        def objective(th):
            return scale * (((R @ th - yr) ** 2).sum() + lam**2 * ((th - th0) ** 2).sum())

        best, best_loss = None, float("inf")
        for start in starts:
            if start not in ("prior", "ridge"):
                raise ValueError(f"unknown start {start!r}; use 'prior' or 'ridge'")
            z0, ctx = desc.consistent_init(th0.numpy() if start == "prior" else self._ridge_solve(A, y, lam))
            z = z0.clone().requires_grad_(True)
            opt = torch.optim.LBFGS(
                [z],
                lr=1.0,
                max_iter=iterations,
                tolerance_grad=1e-14,
                tolerance_change=1e-16,
                line_search_fn="strong_wolfe",
            )

            def closure(z=z, ctx=ctx, opt=opt):
                opt.zero_grad()
                loss = objective(desc.consistent_theta(z, ctx))
                loss.backward()
                return loss

            for _ in range(5):
                opt.step(closure)
            with torch.no_grad():
                theta = desc.consistent_theta(z, ctx)
                loss = float(objective(theta))
            if best is None or loss < best_loss:  # a NaN loss never wins
                best, best_loss = theta, loss
        self.theta.copy_(best.to(self.dtype).expand(self.S, -1))
        return best.numpy()

    def fit(self, arrays: dict[str, np.ndarray]) -> np.ndarray:
        args = (arrays["q"], arrays["qd"], arrays["qdd"], arrays["tau"])
        return self.fit_consistent(*args) if self.consistent else self.fit_ridge(*args)

    # ---- dynamics ---------------------------------------------------------------------------
    def dynamics(self, seed_index: int | None = None):
        """A numpy DynamicsModel: for one seed the description's own view of its parameters where it
        has one (a tree: sim's rigid-body model plus the Coulomb term; a snapshot of theta), else
        the generic views of :meth:`learners.models.base.StackedModel.dynamics`."""
        view = getattr(self.description, "dynamics", None)
        if seed_index is None or view is None:
            return super().dynamics(seed_index)
        if not -self.S <= seed_index < self.S:
            raise IndexError(f"seed index {seed_index} out of range for {self.S} seeds")
        return view(self.theta[seed_index].double().numpy())

    def _id(self, q, qd, qdd):
        q, qd, qdd = self._t(q), self._t(qd), self._t(qdd)
        return self.description.inverse_dynamics(self.theta[:, None, :], q, qd, qdd)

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
        """T = 1/2 qd^T H qd; V from the description (planar chain or tree, gravity's potential)."""
        q, qd = self._t(q), self._t(qd)
        H = self.mass_matrix_t(q)
        T = 0.5 * torch.einsum("sbi,sbij,sbj->sb", qd, H, qd)
        return T, self.description.potential(self.theta[:, None, :], q)
