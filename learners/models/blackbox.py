"""Black-box Lagrangian (one network for L(q, qd)) and black-box Hamiltonian (one network for H(q, p)).

Input derivatives come from the stacked MLP by hand-written passes, with the sin/cos feature
transform applied by the chain rule: gradients by one reverse pass, the Euler-Lagrange residual by
one Hessian-vector product (:meth:`learners.nets.StackedMLP.gradient_hvp`; ~12x cheaper per
training step than the full Hessian), the full Hessian rows, where a forward model needs them, by
forward-mode propagation (:meth:`~learners.nets.StackedMLP.derivatives`). Shapes: ``q, qd, p
[S, B, n]``.

Black-box Lagrangian (paper Sec. 4.4):
    tau = L_qdqd qdd + L_qdq qd - L_q          (Euler-Lagrange)
    qdd = L_qdqd^-1 (tau - L_qdq qd + L_q)     (solve, not inverse)
A singular or indefinite Hessian ``L_qdqd`` makes the forward model undefined; ``forward_t`` reports
it per sample in ``valid`` (``False``) and returns NaN there rather than a silent inf/NaN.

Black-box Hamiltonian:  qd = H_p,  pdot = -H_q + tau. In (q, qd) coordinates (the DynamicsModel
protocol) p is recovered from qd by Newton's method on ``H_p(q, p) = qd`` (exact in one step for a
quadratic kinetic energy), ``qdd = H_pq qd + H_pp pdot``.

``dynamics(k)`` is the float64 numpy view of seed k for the control loop
(:mod:`learners.models.views`: the same equations on the network's numpy forward-mode derivatives).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from learners.models.base import StackedModel
from learners.models.views_blackbox import BlackBoxHamiltonianDynamics, BlackBoxLagrangianDynamics
from learners.nets import FeatureTransform, StackedMLP, seed_generators, small_eigvalsh, small_solve

HESSIAN_RCOND = 1e-7  # |lambda_min| / |lambda_max| below this (or lambda_min <= 0): singular/indefinite


def _bsolve(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return small_solve(A, b)


def _safe_solve(A: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve the symmetric systems ``A x = b`` where they are well conditioned; NaN and ``valid=False``
    elsewhere (never an exception or a silent inf)."""
    eig = small_eigvalsh(A.detach())
    amax = eig.abs().max(-1).values
    valid = torch.isfinite(eig).all(-1) & (eig.abs().min(-1).values > HESSIAN_RCOND * amax) & (amax > 0)
    eye = torch.eye(A.shape[-1], dtype=A.dtype)
    x = _bsolve(torch.where(valid[..., None, None], A, eye), torch.where(valid[..., None], b, 0.0))
    return torch.where(valid[..., None], x, torch.full_like(x, float("nan"))), valid


class _EnergyNetModel(StackedModel):
    """Shared part: one scalar network of ``[z(q), v]`` with v = qd or p."""

    def __init__(
        self,
        n_dof: int,
        seeds: Sequence[int],
        width: int = 64,
        depth: int = 2,
        activation: str = "tanh",
        continuous: Sequence[bool] | None = None,
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__(n_dof, seeds, dtype)
        self.features = FeatureTransform(continuous if continuous is not None else [False] * n_dof)
        gens = seed_generators(self.seeds)
        self.net = StackedMLP(self.features.dim + n_dof, 1, width, depth, activation, gens, dtype)
        self.config = dict(
            width=width, depth=depth, activation=activation, continuous=self.features.continuous
        )

    def fit_scales(self, arrays: dict[str, np.ndarray]) -> None:
        key = "qd" if self.coords == "qd" else "p"
        if key not in arrays:
            return
        sd = np.std(arrays[key], axis=0)
        scale = np.concatenate([np.ones(self.features.dim), np.where(sd > 0, sd, 1.0)])
        self.net.set_scales(in_scale=scale)

    def _derivs(self, q: torch.Tensor, v: torch.Tensor, hessian: bool):
        """E, E_q [S,B,n], E_v [S,B,n], (E_vv [S,B,n,n], E_vq [S,B,n,n]) for E = L or H."""
        z, dz = self.features.transform(q)  # [S,B,m], [S,B,m,n]
        m = self.features.dim
        x = torch.cat([z, v], -1)
        if not hessian:  # the gradient by one reverse pass
            y, g, _ = self.net.gradient_hvp(x)
            return y, torch.einsum("sbm,sbmn->sbn", g[..., :m], dz), g[..., m:], None, None
        rows = list(range(m, m + self.n_dof))
        y, J, Hr = self.net.derivatives(x, rows)
        J = J[:, :, 0]  # [S,B,d]
        E_q = torch.einsum("sbm,sbmn->sbn", J[..., :m], dz)
        E_v = J[..., m:]
        Hr = Hr[:, :, 0]  # [S,B,n(v rows),d]
        E_vv = Hr[..., m:]
        E_vq = torch.einsum("sbrm,sbmn->sbrn", Hr[..., :m], dz)
        return y[..., 0], E_q, E_v, 0.5 * (E_vv + E_vv.transpose(-1, -2)), E_vq


class BlackBoxLagrangian(_EnergyNetModel):
    """``delan-blackbox``: one network L(q, qd); forward model through the Hessian d2L/dqd2."""

    name = "delan-blackbox"
    coords = "qd"

    def dynamics(self, seed_index: int | None = None) -> BlackBoxLagrangianDynamics:
        """The float64 numpy DynamicsModel of one seed (or all): the network and its input derivatives
        in numpy (:class:`learners.models.views_blackbox.BlackBoxLagrangianDynamics`: a snapshot of the
        weights)."""
        return BlackBoxLagrangianDynamics(self, seed_index)

    def inverse_t(self, q, qd, qdd):
        """Euler-Lagrange residual ``L_vv qdd + L_vq qd - L_q``: the first two terms are one
        Hessian-vector product along the input direction ``(dz/dq qd, qdd)``."""
        q, qd, qdd = self._t(q), self._t(qd), self._t(qdd)
        z, dz = self.features.transform(q)  # [S,B,m], [S,B,m,n]
        m = self.features.dim
        zdot = torch.einsum("sbmn,sbn->sbm", dz, qd)
        _, g, hu = self.net.gradient_hvp(torch.cat([z, qd], -1), torch.cat([zdot, qdd], -1))
        return hu[..., m:] - torch.einsum("sbm,sbmn->sbn", g[..., :m], dz)

    def inverse_forward_t(self, q, qd, qdd, tau):
        """(tau_hat, qdd_hat, valid) sharing one evaluation of the derivatives."""
        q, qd, qdd, tau = self._t(q), self._t(qd), self._t(qdd), self._t(tau)
        _, L_q, _, L_vv, L_vq = self._derivs(q, qd, True)
        Lvq_qd = (L_vq @ qd.unsqueeze(-1)).squeeze(-1)
        tau_hat = (L_vv @ qdd.unsqueeze(-1)).squeeze(-1) + Lvq_qd - L_q
        valid = self.hessian_valid(L_vv)
        eye = torch.eye(self.n_dof, dtype=q.dtype)
        qdd_hat = _bsolve(torch.where(valid[..., None, None], L_vv, eye), tau - Lvq_qd + L_q)
        return tau_hat, torch.where(valid[..., None], qdd_hat, torch.full_like(qdd_hat, float("nan"))), valid

    def hessian_valid(self, L_vv: torch.Tensor) -> torch.Tensor:
        """``[S,B]`` True where L_qdqd is positive definite and well conditioned."""
        eig = small_eigvalsh(L_vv.detach())
        finite = torch.isfinite(eig).all(-1)
        lo, hi = eig[..., 0], eig.abs().max(-1).values
        return finite & (lo > HESSIAN_RCOND * hi) & (hi > 0)

    def forward_t(self, q, qd, tau):
        q, qd, tau = self._t(q), self._t(qd), self._t(tau)
        _, L_q, _, L_vv, L_vq = self._derivs(q, qd, True)
        valid = self.hessian_valid(L_vv)
        eye = torch.eye(self.n_dof, dtype=q.dtype)
        A = torch.where(valid[..., None, None], L_vv, eye)  # keep the solve finite where invalid
        rhs = tau - (L_vq @ qd.unsqueeze(-1)).squeeze(-1) + L_q
        qdd = _bsolve(A, rhs)
        qdd = torch.where(valid[..., None], qdd, torch.full_like(qdd, float("nan")))
        return qdd, valid

    def mass_matrix_t(self, q):
        q = self._t(q)
        return self._derivs(q, torch.zeros_like(q), True)[3]

    def energy_t(self, q, qd):
        """T = E - V with E = qd.L_qd - L and V = -L(q, 0) (black-box split at qd = 0)."""
        q, qd = self._t(q), self._t(qd)
        L, _, L_v, _, _ = self._derivs(q, qd, False)
        L0 = self._derivs(q, torch.zeros_like(qd), False)[0]
        E = (qd * L_v).sum(-1) - L
        return E + L0, -L0


class BlackBoxHamiltonian(_EnergyNetModel):
    """``hnn-blackbox``: one network H(q, p); state (q, p)."""

    name = "hnn-blackbox"
    coords = "p"
    newton_iterations = 3

    def dynamics(self, seed_index: int | None = None) -> BlackBoxHamiltonianDynamics:
        """The float64 numpy DynamicsModel of one seed (or all) (:class:`learners.models.views_blackbox.
        BlackBoxHamiltonianDynamics`: a snapshot of the weights)."""
        return BlackBoxHamiltonianDynamics(self, seed_index)

    def hamiltonian_t(self, q, p):
        return self._derivs(self._t(q), self._t(p), False)[0]

    def rhs_native_t(self, q, p, tau):
        """``(qd = H_p, pdot = -H_q + tau)``."""
        _, H_q, H_p, _, _ = self._derivs(q, p, False)
        return H_p, tau - H_q

    def inverse_native_t(self, q, p, pdot):
        """``tau = pdot + H_q``."""
        _, H_q, _, _, _ = self._derivs(self._t(q), self._t(p), False)
        return self._t(pdot) + H_q

    def to_native_checked(self, q, qd):
        """(p, valid): p with H_p(q, p) = qd by Newton's method from p = 0; ``valid`` [S,B] is False
        where it did not converge (relative residual above 1e-6) and p is NaN there."""
        p = torch.zeros_like(qd)
        for _ in range(self.newton_iterations):
            _, _, H_p, H_pp, _ = self._derivs(q, p, True)
            step, _ = _safe_solve(H_pp, H_p - qd)
            p = p - step
        res = self._derivs(q, p, False)[2] - qd
        tol = 1e-6 * (1.0 + qd.abs().amax(-1))
        valid = torch.isfinite(p).all(-1) & (res.abs().amax(-1) <= tol)
        return torch.where(valid[..., None], p, torch.full_like(p, float("nan"))), valid

    def to_native(self, q, qd):
        return self.to_native_checked(q, qd)[0]

    def velocity(self, q, p):
        return self._derivs(q, p, False)[2]

    def rhs_t(self, q, p, tau):
        qd, pdot = self.rhs_native_t(q, p, tau)
        valid = torch.isfinite(qd).all(-1) & torch.isfinite(pdot).all(-1)
        return qd, pdot, valid

    def forward_t(self, q, qd, tau):
        q, qd, tau = self._t(q), self._t(qd), self._t(tau)
        p, ok = self.to_native_checked(q, qd)
        _, H_q, _, H_pp, H_pq = self._derivs(q, p, True)
        pdot = tau - H_q
        qdd = (H_pq @ qd.unsqueeze(-1) + H_pp @ pdot.unsqueeze(-1)).squeeze(-1)
        return qdd, ok & torch.isfinite(qdd).all(-1)

    def inverse_t(self, q, qd, qdd):
        q, qd, qdd = self._t(q), self._t(qd), self._t(qdd)
        p = self.to_native(q, qd)
        _, H_q, _, H_pp, H_pq = self._derivs(q, p, True)
        pdot, _ = _safe_solve(H_pp, qdd - (H_pq @ qd.unsqueeze(-1)).squeeze(-1))
        return pdot + H_q

    def mass_matrix_t(self, q):
        q = self._t(q)
        H_pp = self._derivs(q, torch.zeros_like(q), True)[3]
        n = self.n_dof
        eye = torch.eye(n, dtype=q.dtype).expand(*H_pp.shape)
        return torch.stack([_safe_solve(H_pp, eye[..., i])[0] for i in range(n)], -1)

    def energy_t(self, q, qd):
        """T = H(q, p) - H(q, 0), V = H(q, 0), with p from qd."""
        q, qd = self._t(q), self._t(qd)
        p = self.to_native(q, qd)
        H = self._derivs(q, p, False)[0]
        V = self._derivs(q, torch.zeros_like(p), False)[0]
        return H - V, V
