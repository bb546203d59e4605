"""``delan-structured`` and ``hnn-structured``: wrappers over :mod:`learners.reference`.

The structured maths (Cholesky mass matrix ``H = L L^T + eps I`` with softplus shift ``alpha``,
potential ``V(q)``, Euler-Lagrange / Hamilton equations) lives in
:class:`learners.reference.StructuredLagrangianRef` / :class:`~learners.reference.StructuredHamiltonianRef`
(stacked weights ``[S, ...]``, states ``[S, B, n]``); these classes adapt them to
:class:`learners.models.base.StackedModel`. Rollouts (evaluation and the multi-step loss) always run
in the Warp kernels through :mod:`learners.warp_bridge` (Warp is a hard dependency: a failed import
is an error, never a slower path). The one-step losses (inverse, forward, the combined pair from one
network pass, Hamilton's equations) run on the Warp kernels too (``use_warp=True``, the default;
``benchmarks.training``: DeLaN 1.08x the torch reference per epoch, 1.57x per full batch, HNN 0.88x);
``use_warp=False`` evaluates the torch reference (the tests' golden model). Both agree to 1e-12
in float64. ``dynamics(k)`` is the controller's float64 numpy view of seed k on
the Warp control call (:class:`learners.models.views.WarpDynamics`).

The structured Hamiltonian's state is (q, p); in (q, qd) coordinates ``p = H qd`` and
``qdd = d/dt (H^-1 p) = (dH^-1/dq . qd) p + H^-1 pdot`` (a directional derivative along qd).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from learners import warp_bridge
from learners.models.base import StackedModel
from learners.models.views import WarpDynamics
from learners.reference import MLPSpec, StructuredHamiltonianRef, StructuredLagrangianRef, _directional


def _spec(n_dof, width, depth, activation, continuous, alpha, eps, shared_trunk) -> MLPSpec:
    return MLPSpec(
        n_dof=n_dof,
        width=width,
        depth=depth,
        activation=activation,
        sincos=tuple(bool(c) for c in (continuous or [False] * n_dof)),
        alpha=alpha,
        eps=eps,
        shared_trunk=shared_trunk,
    )


class _StructuredWrapper(StackedModel):
    ref_cls: type = StructuredLagrangianRef

    def __init__(
        self,
        n_dof: int,
        seeds: Sequence[int],
        width: int = 64,
        depth: int = 2,
        activation: str = "tanh",
        continuous: Sequence[bool] | None = None,
        alpha: float = 1.0,
        eps: float = 1e-2,
        shared_trunk: bool = False,
        dtype: torch.dtype = torch.float32,
        use_warp: bool = True,
    ):
        super().__init__(n_dof, seeds, dtype)
        self.spec = _spec(n_dof, width, depth, activation, continuous, alpha, eps, shared_trunk)
        self.ref = self.ref_cls(self.spec, self.seeds, dtype)
        self.use_warp = bool(use_warp)
        self.config = dict(
            width=width,
            depth=depth,
            activation=activation,
            continuous=list(self.spec.sincos),
            alpha=alpha,
            eps=eps,
            shared_trunk=shared_trunk,
        )


def _rollout_with_grad(self, q0, v0, tau, dt: float, substeps: int):
    """Differentiable RK4 rollout through the Warp kernels and their hand-written adjoints:
    ``(x, v, valid)`` like :func:`learners.losses.rk4_rollout` (gradients w.r.t. the weights and
    the inputs). ``valid`` turns False from the first non-finite state."""
    x, v = warp_bridge.warp_rollout(self.ref, self._t(q0), self._t(v0), self._t(tau), dt, substeps)
    ok = torch.isfinite(x).all(-1) & torch.isfinite(v).all(-1)
    ok = torch.cummin(ok.to(torch.int8), dim=2).values.bool()
    return x, v, ok


def _fast_rollout(self, q0, v0, tau, dt: float, substeps: int):
    """:func:`_rollout_with_grad` for evaluation: states past the first non-finite one are NaN."""
    x, v, ok = _rollout_with_grad(self, q0, v0, tau, dt, substeps)
    nan = torch.full_like(x, float("nan"))
    return torch.where(ok[..., None], x, nan), torch.where(ok[..., None], v, nan), ok


def _dynamics(self, seed_index: int | None = None) -> WarpDynamics:
    """The float64 numpy DynamicsModel of one seed (or all) on the Warp control call
    (:class:`learners.models.views.WarpDynamics`: a snapshot of the weights)."""
    return WarpDynamics(self, seed_index)


_StructuredWrapper.fast_rollout = _fast_rollout
_StructuredWrapper.rollout_with_grad = _rollout_with_grad
_StructuredWrapper.dynamics = _dynamics


class StructuredLagrangian(_StructuredWrapper):
    """Structured DeLaN: networks for L(q) (Cholesky of H) and V(q)."""

    name = "delan-structured"
    coords = "qd"
    ref_cls = StructuredLagrangianRef

    def inverse_t(self, q, qd, qdd):
        if self.use_warp:
            return warp_bridge.warp_inverse(self.ref, self._t(q), self._t(qd), self._t(qdd))
        return self.ref.inverse(self._t(q), self._t(qd), self._t(qdd))

    def inverse_forward_t(self, q, qd, qdd, tau):
        """(tau_hat = f^-1(q, qd, qdd), qdd_hat = f(q, qd, tau), valid) from one decomposition."""
        if self.use_warp:
            args = (self._t(q), self._t(qd), self._t(qdd), self._t(tau))
            tau_hat, qdd_hat = warp_bridge.warp_inverse_forward(self.ref, *args)
            return tau_hat, qdd_hat, torch.isfinite(qdd_hat).all(-1)
        q, qd, qdd, tau = self._t(q), self._t(qd), self._t(qdd), self._t(tau)
        hqdd, c, g = self.ref.decomposition(q, qd, qdd)
        chol = torch.linalg.cholesky(self.ref.mass_matrix(q))
        qdd_hat = torch.cholesky_solve((tau - c - g)[..., None], chol)[..., 0]
        return hqdd + c + g, qdd_hat, torch.isfinite(qdd_hat).all(-1)

    def decomposition_t(self, q, qd, qdd):
        """(H qdd, c, g), each [S, B, n]."""
        return self.ref.decomposition(self._t(q), self._t(qd), self._t(qdd))

    def forward_t(self, q, qd, tau):
        if self.use_warp:
            qdd = warp_bridge.warp_forward(self.ref, self._t(q), self._t(qd), self._t(tau))
        else:
            qdd = self.ref.forward(self._t(q), self._t(qd), self._t(tau))
        return qdd, torch.isfinite(qdd).all(-1)

    def mass_matrix_t(self, q):
        return self.ref.mass_matrix(self._t(q))

    def gravity_t(self, q):
        return self.ref.gravity(self._t(q))

    def coriolis_t(self, q, qd):
        return self.ref.coriolis(self._t(q), self._t(qd))

    def inertial_t(self, q, qdd):
        return self.mass_matrix_t(q).matmul(self._t(qdd).unsqueeze(-1)).squeeze(-1)

    def energy_t(self, q, qd):
        return self.ref.energy(self._t(q), self._t(qd))


class StructuredHamiltonian(_StructuredWrapper):
    """Structured HNN: networks for the Cholesky factor of H^-1(q) and V(q); state (q, p)."""

    name = "hnn-structured"
    coords = "p"
    ref_cls = StructuredHamiltonianRef

    def rhs_native_t(self, q, p, tau):
        """``(qd, pdot)`` from Hamilton's equations."""
        if self.use_warp:
            return warp_bridge.warp_forward(self.ref, self._t(q), self._t(p), self._t(tau))
        return self.ref.forward(self._t(q), self._t(p), self._t(tau))

    def inverse_native_t(self, q, p, pdot):
        if self.use_warp:
            return warp_bridge.warp_inverse(self.ref, self._t(q), self._t(p), self._t(pdot))
        return self.ref.inverse(self._t(q), self._t(p), self._t(pdot))

    def to_native(self, q, qd):
        minv = self.ref.inverse_mass_matrix(self._t(q))
        return torch.linalg.solve(minv, self._t(qd).unsqueeze(-1)).squeeze(-1)

    def velocity(self, q, p):
        return self.ref.inverse_mass_matrix(q).matmul(p.unsqueeze(-1)).squeeze(-1)

    def rhs_t(self, q, p, tau):
        qd, pdot = self.rhs_native_t(q, p, tau)
        return qd, pdot, torch.isfinite(qd).all(-1) & torch.isfinite(pdot).all(-1)

    def _minv_dot_p(self, q, p, qd):
        """(H^-1 p, (d/dt H^-1) p) with dq/dt = qd and p held."""
        with torch.enable_grad():
            qv = q if q.requires_grad else q.detach().requires_grad_(True)
            y = self.ref.inverse_mass_matrix(qv).matmul(p.unsqueeze(-1)).squeeze(-1)
            return y, _directional(y, qv, qd)

    def forward_t(self, q, qd, tau):
        q, qd, tau = self._t(q), self._t(qd), self._t(tau)
        p = self.to_native(q, qd)
        _, pdot = self.ref.forward(q, p, tau)
        with torch.enable_grad():
            qv = q if q.requires_grad else q.detach().requires_grad_(True)
            minv = self.ref.inverse_mass_matrix(qv)
            y = minv.matmul(p.unsqueeze(-1)).squeeze(-1)
            dminv_p = _directional(y, qv, qd)
        qdd = dminv_p + minv.matmul(pdot.unsqueeze(-1)).squeeze(-1)
        return qdd, torch.isfinite(qdd).all(-1)

    def inverse_t(self, q, qd, qdd):
        q, qd, qdd = self._t(q), self._t(qd), self._t(qdd)
        p = self.to_native(q, qd)
        with torch.enable_grad():
            qv = q if q.requires_grad else q.detach().requires_grad_(True)
            minv = self.ref.inverse_mass_matrix(qv)
            y = minv.matmul(p.unsqueeze(-1)).squeeze(-1)
            dminv_p = _directional(y, qv, qd)
        pdot = torch.linalg.solve(minv, (qdd - dminv_p).unsqueeze(-1)).squeeze(-1)
        return self.ref.inverse(q, p, pdot)

    def mass_matrix_t(self, q):
        return self.ref.mass_matrix(self._t(q))

    def gravity_t(self, q):
        return self.ref.gravity(self._t(q))

    def inertial_t(self, q, qdd):
        return self.mass_matrix_t(q).matmul(self._t(qdd).unsqueeze(-1)).squeeze(-1)

    def energy_t(self, q, qd):
        q, qd = self._t(q), self._t(qd)
        return self.ref.energy(q, self.to_native(q, qd))
