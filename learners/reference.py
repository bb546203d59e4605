"""Plain-torch reference of the structured Lagrangian (DeLaN) and structured Hamiltonian models.

Autograd-based and written independently of the Warp kernels; the tests compare the two with the
same weights. Everything is batched over a leading **seed axis S** (S independent weight sets) and
states are ``[S, B, n]``; float32 or float64 (the dtype of the parameters).

Stacked-weights layout (shared with ``warp_kernels`` and ``learners.warp_bridge``)
-------------------------------------------------------------------------------
``spec = MLPSpec(n_dof=n, width=W, depth=D, activation="softplus"|"tanh", sincos=(...), alpha, eps,
shared_trunk)``.

* Input features ``x(q)``: joint ``j`` contributes ``q_j`` or, where ``sincos[j]`` (a continuous
  joint), ``(sin q_j, cos q_j)``, in joint order; ``n_in = n + sum(sincos)``.
* Cholesky head: ``m = n (n + 1) / 2`` outputs ``l``; ``l[:n]`` is the raw diagonal,
  ``L_ii = softplus(l_i + alpha) + eps``; ``l[n:]`` fills the strictly lower triangle row by row
  (``(1,0), (2,0), (2,1), (3,0), ...``, i.e. ``torch.tril_indices(n, n, -1)`` order).
* Lagrangian: ``H(q) = L L^T + eps I`` (the mass matrix). Hamiltonian: ``L L^T + eps I = H^-1(q)``.
* Potential ``V(q)``: a linear head on the trunk's last hidden layer.
* Every network is ``h_0 = x``, ``h_{k+1} = act(W_k h_k + b_k)`` for ``k < D``, head ``W_h h_D + b_h``.
* Parameter names (``param_names(spec)``, this order is also the init draw order and the order the
  Warp path takes), each tensor with a leading ``S``; weights ``[S, out, in]``, biases ``[S, out]``:

  - ``shared_trunk=True``:  ``trunk_w0 [S,W,n_in], trunk_b0 [S,W], ..., trunk_w{D-1} [S,W,W],
    trunk_b{D-1}, trunk_wh [S, m + 1, W], trunk_bh [S, m + 1]`` (head rows ``0..m-1`` are ``l``,
    row ``m`` is ``V``).
  - ``shared_trunk=False``: ``lnet_w0 .. lnet_w{D-1}, lnet_b*, lnet_wh [S, m, W], lnet_bh [S, m]``
    then ``vnet_w0 .. vnet_bh`` with ``vnet_wh [S, 1, W]``.

* Init (``init_params``): for seed index ``k`` a ``torch.Generator`` seeded with ``seeds[k]`` draws,
  in ``param_names`` order, each weight then bias ``~ U(-1/sqrt(in), 1/sqrt(in))`` in float64 (the
  ``torch.nn.Linear`` default), then casts to ``dtype``. Seed ``k`` depends on ``seeds[k]`` only.

Conventions: ``c(q, qd) = dH/dt qd - 1/2 d(qd^T H qd)/dq``, ``g = dV/dq``,
``tau = H qdd + c + g``; Hamiltonian ``Ham = 1/2 p^T H^-1 p + V``, ``qdot = dHam/dp``,
``pdot = -dHam/dq + tau``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import nn

from warp_kernels.spec import ACTIVATIONS, MLPSpec, head_size, net_names, param_names, param_shapes

__all__ = [
    "ACTIVATIONS",
    "MLPSpec",
    "head_size",
    "net_names",
    "param_names",
    "param_shapes",
    "init_params",
    "features",
    "StructuredLagrangianRef",
    "StructuredHamiltonianRef",
    "rollout",
]


def init_params(
    spec: MLPSpec, seeds: Sequence[int], dtype: torch.dtype = torch.float32
) -> dict[str, torch.Tensor]:
    """Stacked initial parameters {name: [S, ...]}; seed k is drawn from Generator(seeds[k]) only."""
    shapes = param_shapes(spec)
    per_seed: list[dict[str, torch.Tensor]] = []
    for seed in seeds:
        gen = torch.Generator().manual_seed(int(seed))
        d = {}
        for name, shape in shapes.items():
            fan_in = shape[-1] if name.split("_")[-1].startswith("w") else shapes[_weight_of(name)][-1]
            bound = 1.0 / math.sqrt(fan_in)
            d[name] = (torch.rand(shape, generator=gen, dtype=torch.float64) * 2.0 - 1.0) * bound
        per_seed.append(d)
    return {name: torch.stack([d[name] for d in per_seed]).to(dtype) for name in shapes}


def _weight_of(bias_name: str) -> str:
    net, tag = bias_name.rsplit("_", 1)
    return f"{net}_w{tag[1:]}"


def softplus(x: torch.Tensor) -> torch.Tensor:
    """Exact softplus log(1 + e^x) (torch's default switches to x above 20, off by ~2e-9)."""
    return torch.logaddexp(x, torch.zeros_like(x))


def _act(spec: MLPSpec) -> Callable[[torch.Tensor], torch.Tensor]:
    return softplus if spec.activation == "softplus" else torch.tanh


def features(spec: MLPSpec, q: torch.Tensor) -> torch.Tensor:
    """Network input x(q) [S, B, n_in] from q [S, B, n] (sin/cos pairs for continuous joints)."""
    cols = []
    for j, sc in enumerate(spec.sincos):
        if sc:
            cols += [torch.sin(q[..., j]), torch.cos(q[..., j])]
        else:
            cols.append(q[..., j])
    return torch.stack(cols, dim=-1)


def _dense(w: torch.Tensor, b: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    # w [S, out, in], b [S, out], h [S, B, in] -> [S, B, out]
    return torch.einsum("soi,sbi->sbo", w, h) + b[:, None, :]


def _check_state(spec: MLPSpec, name: str, x: torch.Tensor, s: int | None = None) -> None:
    if x.ndim != 3 or x.shape[-1] != spec.n_dof or (s is not None and x.shape[0] != s):
        want = f"[{s if s is not None else 'S'}, B, {spec.n_dof}]"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")


class _StructuredBase(nn.Module):
    """Shared network part: Cholesky factor L(q) and potential V(q) from stacked weights."""

    def __init__(
        self,
        spec: MLPSpec,
        seeds: Sequence[int] | int = 1,
        dtype: torch.dtype = torch.float32,
        params: dict[str, torch.Tensor] | None = None,
    ) -> None:
        super().__init__()
        self.spec = spec
        if params is None:
            seeds = list(range(seeds)) if isinstance(seeds, int) else list(seeds)
            params = init_params(spec, seeds, dtype)
        shapes = param_shapes(spec)
        s = next(iter(params.values())).shape[0]
        for name, shape in shapes.items():
            if tuple(params[name].shape) != (s, *shape):
                raise ValueError(f"param {name} must have shape {(s, *shape)}, got {params[name].shape}")
        self.params = nn.ParameterDict({k: nn.Parameter(params[k].detach().clone()) for k in shapes})
        self.n_dof = spec.n_dof

    @property
    def n_seeds(self) -> int:
        return next(iter(self.params.values())).shape[0]

    def _trunk(self, net: str, x: torch.Tensor) -> torch.Tensor:
        act = _act(self.spec)
        h = x
        for k in range(self.spec.depth):
            h = act(_dense(self.params[f"{net}_w{k}"], self.params[f"{net}_b{k}"], h))
        return _dense(self.params[f"{net}_wh"], self.params[f"{net}_bh"], h)

    def chol_and_potential(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(L [S, B, n, n] lower triangular, V [S, B]) at q [S, B, n]."""
        _check_state(self.spec, "q", q, self.n_seeds)
        spec, n, m = self.spec, self.spec.n_dof, self.spec.n_chol
        x = features(spec, q)
        if spec.shared_trunk:
            out = self._trunk("trunk", x)
            lraw, v = out[..., :m], out[..., m]
        else:
            lraw, v = self._trunk("lnet", x), self._trunk("vnet", x)[..., 0]
        diag = softplus(lraw[..., :n] + spec.alpha) + spec.eps
        lmat = torch.diag_embed(diag)
        if n > 1:
            ii, jj = torch.tril_indices(n, n, -1)
            lower = torch.zeros_like(lmat)
            lower[..., ii, jj] = lraw[..., n:]
            lmat = lmat + lower
        return lmat, v

    def _pd_matrix(self, q: torch.Tensor) -> torch.Tensor:
        lmat, _ = self.chol_and_potential(q)
        eye = torch.eye(self.spec.n_dof, dtype=lmat.dtype, device=lmat.device)
        return lmat @ lmat.transpose(-1, -2) + self.spec.eps * eye

    def potential(self, q: torch.Tensor) -> torch.Tensor:
        """V(q) [S, B] in J."""
        return self.chol_and_potential(q)[1]

    def gravity(self, q: torch.Tensor) -> torch.Tensor:
        """g(q) = dV/dq [S, B, n] (differentiable w.r.t. the weights)."""
        with torch.enable_grad():
            qv = q.detach().requires_grad_(True) if not q.requires_grad else q
            v = self.potential(qv)
            (g,) = torch.autograd.grad(v.sum(), qv, create_graph=True)
        return g

    def decomposition(
        self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(H qdd, c, g), each [S, B, n], from H = ``mass_matrix`` and V by autograd:
        c = dH/dt qd - 1/2 d(qd^T H qd)/dq, g = dV/dq; their sum is the inverse-model torque."""
        _check_state(self.spec, "qd", qd, self.n_seeds)
        _check_state(self.spec, "qdd", qdd, self.n_seeds)
        with torch.enable_grad():
            qv = q if q.requires_grad else q.detach().requires_grad_(True)
            hmat = self.mass_matrix(qv)
            v = self.potential(qv)
            hqd = torch.einsum("sbij,sbj->sbi", hmat, qd)
            hdot_qd = _directional(hqd, qv, qd)  # dH/dt qd with dq/dt = qd
            quad = (qd * hqd).sum(-1)
            (dquad,) = torch.autograd.grad(quad.sum(), qv, create_graph=True)
            (g,) = torch.autograd.grad(v.sum(), qv, create_graph=True)
            c = hdot_qd - 0.5 * dquad
            hqdd = torch.einsum("sbij,sbj->sbi", hmat, qdd)
        return hqdd, c, g

    def coriolis(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """c(q, qd) [S, B, n]."""
        return self.decomposition(q, qd, torch.zeros_like(qd))[1]


def _directional(y: torch.Tensor, q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Per-sample Jacobian-vector product (dy/dq) v by the double-backward trick (pure reverse mode)."""
    u = torch.zeros_like(y, requires_grad=True)
    (gq,) = torch.autograd.grad(y, q, grad_outputs=u, create_graph=True)
    (jv,) = torch.autograd.grad(gq, u, grad_outputs=v, create_graph=True)
    return jv


class StructuredLagrangianRef(_StructuredBase):
    """Structured DeLaN: H(q) = L L^T + eps I, V(q); tau = H qdd + c + g. States [S, B, n]."""

    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """H(q) [S, B, n, n]."""
        return self._pd_matrix(q)

    def inverse(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor:
        """tau = H qdd + c + g [S, B, n]."""
        hqdd, c, g = self.decomposition(q, qd, qdd)
        return hqdd + c + g

    def forward(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """qdd = H^-1 (tau - c - g) [S, B, n] (Cholesky solve)."""
        _check_state(self.spec, "tau", tau, self.n_seeds)
        _, c, g = self.decomposition(q, qd, torch.zeros_like(qd))
        hmat = self.mass_matrix(q)
        chol = torch.linalg.cholesky(hmat)
        return torch.cholesky_solve((tau - c - g)[..., None], chol)[..., 0]

    def energy(self, q: torch.Tensor, qd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(T = 1/2 qd^T H qd, V), each [S, B], in J."""
        hmat, v = self.mass_matrix(q), self.potential(q)
        return 0.5 * torch.einsum("sbi,sbij,sbj->sb", qd, hmat, qd), v

    def state_derivative(
        self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(dq/dt, dqd/dt) = (qd, forward(q, qd, tau)) for the integrators."""
        return qd, self.forward(q, qd, tau)


class StructuredHamiltonianRef(_StructuredBase):
    """Structured HNN: the network predicts H^-1(q) = L L^T + eps I and V(q); state (q, p).

    Ham(q, p) = 1/2 p^T H^-1 p + V; qdot = H^-1 p; pdot = -dHam/dq + tau.
    """

    def inverse_mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """H^-1(q) [S, B, n, n] (what the network predicts)."""
        return self._pd_matrix(q)

    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """H(q) [S, B, n, n], the inverse of the predicted matrix."""
        return torch.linalg.inv(self.inverse_mass_matrix(q))

    def hamiltonian_grad(self, q: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(dHam/dq, dHam/dp), each [S, B, n]."""
        _check_state(self.spec, "p", p, self.n_seeds)
        with torch.enable_grad():
            qv = q if q.requires_grad else q.detach().requires_grad_(True)
            minv = self.inverse_mass_matrix(qv)
            v = self.potential(qv)
            ham = 0.5 * torch.einsum("sbi,sbij,sbj->sb", p, minv, p) + v
            (dq,) = torch.autograd.grad(ham.sum(), qv, create_graph=True)
        return dq, torch.einsum("sbij,sbj->sbi", minv, p)

    def forward(
        self, q: torch.Tensor, p: torch.Tensor, tau: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(qdot, pdot) = (H^-1 p, -dHam/dq + tau), each [S, B, n]."""
        _check_state(self.spec, "tau", tau, self.n_seeds)
        dq, dp = self.hamiltonian_grad(q, p)
        return dp, tau - dq

    def inverse(self, q: torch.Tensor, p: torch.Tensor, pdot: torch.Tensor) -> torch.Tensor:
        """tau = pdot + dHam/dq [S, B, n]."""
        return pdot + self.hamiltonian_grad(q, p)[0]

    def energy(self, q: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(T = 1/2 p^T H^-1 p, V), each [S, B], in J."""
        minv, v = self.inverse_mass_matrix(q), self.potential(q)
        return 0.5 * torch.einsum("sbi,sbij,sbj->sb", p, minv, p), v

    def state_derivative(
        self, q: torch.Tensor, p: torch.Tensor, tau: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(dq/dt, dp/dt) for the integrators."""
        return self.forward(q, p, tau)


METHODS = ("rk4", "euler", "symplectic_euler")


def rollout(
    model: _StructuredBase,
    x0: torch.Tensor,
    v0: torch.Tensor,
    tau: torch.Tensor,
    dt: float,
    substeps: int = 1,
    method: str = "rk4",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Integrate T steps with zero-order-hold torque; returns (x [S,B,T+1,n], v [S,B,T+1,n]).

    (x, v) is (q, qd) for the Lagrangian and (q, p) for the Hamiltonian model. tau is [S, B, T, n],
    held for each step of dt seconds, split into ``substeps`` equal sub-steps. method: "rk4",
    "euler" (explicit) or "symplectic_euler" (v first, then x with the new v).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if tau.ndim != 4 or tau.shape[:2] != x0.shape[:2] or tau.shape[-1] != x0.shape[-1]:
        raise ValueError(f"tau must be [S, B, T, n] matching x0 {tuple(x0.shape)}, got {tuple(tau.shape)}")
    f = model.state_derivative
    h = dt / substeps
    xs, vs = [x0], [v0]
    x, v = x0, v0
    for t in range(tau.shape[2]):
        u = tau[:, :, t]
        for _ in range(substeps):
            if method == "rk4":
                k1x, k1v = f(x, v, u)
                k2x, k2v = f(x + 0.5 * h * k1x, v + 0.5 * h * k1v, u)
                k3x, k3v = f(x + 0.5 * h * k2x, v + 0.5 * h * k2v, u)
                k4x, k4v = f(x + h * k3x, v + h * k3v, u)
                x = x + h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
                v = v + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
            elif method == "euler":
                dx, dv = f(x, v, u)
                x, v = x + h * dx, v + h * dv
            else:
                _, dv = f(x, v, u)
                v = v + h * dv
                dx, _ = f(x, v, u)
                x = x + h * dx
        xs.append(x)
        vs.append(v)
    return torch.stack(xs, dim=2), torch.stack(vs, dim=2)
