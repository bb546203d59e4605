"""torch.autograd.Functions over the Warp kernels of ``warp_kernels`` (zero-copy, CPU).

A torch module holding the stacked weights (anything with ``.spec: MLPSpec`` and
``.params: {name: Tensor [S, ...]}`` in the ``learners.reference`` layout, e.g.
``StructuredLagrangianRef``) gets ``.grad`` from the hand-written Warp adjoints:

    qdd = warp_forward(model, q, qd, tau)            # Lagrangian  [S, B, n]
    qdot, pdot = warp_forward(model, q, p, tau)      # Hamiltonian
    tau = warp_inverse(model, q, qd, qdd)
    tau_hat, qdd_hat = warp_inverse_forward(model, q, qd, qdd, tau)  # DeLaN's combined loss
    xs, vs = warp_rollout(model, x0, v0, tau_seq, dt, substeps=1, method="rk4")  # [S, B, T+1, n]
    loss = multi_step_loss(model, x0, v0, tau_seq, x_target, v_target, dt)

The kind ("lagrangian" / "hamiltonian") is taken from ``model.kind`` if present, otherwise from
the reference class, or passed explicitly. Bad shapes raise ``sim.errors.ShapeError``.

Each thread keeps, per torch model (for as long as that model lives), one ``StructuredModel`` per
parameter storage (a torch training loop updates its weights in place, so every step finds the
same one), with its workspaces, recorded rollout steps and gradient buffers: a training step
allocates nothing in Warp. A forward pass that autograd will differentiate keeps its network pass
in the model, and its backward reuses it unless another call of the same batch size ran in between
(then it recomputes: the values are the same either way).
"""

from __future__ import annotations

import threading
import weakref
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import torch
import warp as wp

from warp_kernels.errors import KernelShapeError
from warp_kernels.rollout import rollout as _wp_rollout
from warp_kernels.rollout import rollout_vjp as _wp_rollout_vjp
from warp_kernels.spec import MLPSpec, param_names
from warp_kernels.structured import StructuredModel

__all__ = [
    "model_kind",
    "multi_step_loss",
    "warp_forward",
    "warp_inverse",
    "warp_inverse_forward",
    "warp_model",
    "warp_rollout",
]

CACHE_SIZE = 2  # Warp models kept per torch model and thread (least recently used dropped first)


@contextmanager
def _shape_errors() -> Iterator[None]:
    try:
        yield
    except KernelShapeError as exc:
        from sim.errors import ShapeError  # lazy: sim may import heavier pieces

        raise ShapeError(str(exc)) from exc


def model_kind(model: Any, kind: str | None = None) -> str:
    """'lagrangian' or 'hamiltonian' for a torch model (explicit ``kind`` wins)."""
    if kind is not None:
        return kind
    if hasattr(model, "kind"):
        return str(model.kind)
    from learners.reference import StructuredHamiltonianRef

    return "hamiltonian" if isinstance(model, StructuredHamiltonianRef) else "lagrangian"


def _wp(t: torch.Tensor) -> wp.array:
    wp.init()
    return wp.from_torch(t.detach().contiguous())


def warp_model(
    spec: MLPSpec, kind: str, params: list[torch.Tensor], grads: list[torch.Tensor] | None = None
) -> StructuredModel:
    """A new ``StructuredModel`` viewing torch tensors (params in ``param_names(spec)`` order)."""
    names = param_names(spec)
    if len(params) != len(names):
        raise KernelShapeError(f"expected {len(names)} parameter tensors, got {len(params)}")
    wgrads = None if grads is None else {k: _wp(g) for k, g in zip(names, grads, strict=True)}
    return StructuredModel(spec, {k: _wp(p) for k, p in zip(names, params, strict=True)}, kind, wgrads)


@dataclass
class _Entry:
    """A cached model on a parameter storage, the torch tensors its gradient arrays view, and which
    call's network pass each batch size's workspace (slot 0) holds."""

    model: StructuredModel
    grads: list[torch.Tensor]
    owner: dict[int, object] = field(default_factory=dict)

    def take(self, n_states: int, token: object | None) -> None:
        """Mark the workspace of B = n_states as holding ``token``'s pass (None: nobody's)."""
        self.owner[n_states] = token

    def release(self, n_states: int, token: object | None) -> bool:
        """Whether the workspace of B = n_states still holds ``token``'s pass; it is nobody's after."""
        mine = token is not None and self.owner.get(n_states) is token
        self.owner[n_states] = None
        return mine

    def new_grads(self) -> None:
        for g in self.grads:
            g.zero_()

    def grads_out(self) -> list[torch.Tensor]:
        return [g.clone() for g in self.grads]  # autograd may keep what it is given as .grad


_LOCAL = threading.local()


def _entry(owner: Any, kind: str, params: tuple[torch.Tensor, ...]) -> _Entry:
    """This thread's cached Warp model of torch model ``owner`` on these parameter tensors (made on a
    miss). The cache lives as long as ``owner`` (a weak key), so dropped models free their Warp
    workspaces."""
    per_owner = getattr(_LOCAL, "caches", None)
    if per_owner is None:
        per_owner = _LOCAL.caches = weakref.WeakKeyDictionary()
    cache = per_owner.setdefault(owner, OrderedDict())
    key = (
        owner.spec,
        kind,
        tuple((p.data_ptr(), tuple(p.shape), tuple(p.stride()), p.dtype) for p in params),
    )
    entry = cache.get(key)
    if entry is None:
        grads = [torch.zeros(p.shape, dtype=p.dtype) for p in params]
        entry = _Entry(warp_model(owner.spec, kind, list(params), grads), grads)
        cache[key] = entry
        while len(cache) > CACHE_SIZE:
            cache.popitem(last=False)
    cache.move_to_end(key)
    return entry


def _params(model: Any) -> list[torch.Tensor]:
    return [model.params[k] for k in param_names(model.spec)]


def _check_torch(name: str, t: torch.Tensor, params: list[torch.Tensor]) -> None:
    if t.dtype != params[0].dtype:
        raise KernelShapeError(f"{name} must have dtype {params[0].dtype}, got {t.dtype}")
    if t.device.type != "cpu" or params[0].device.type != "cpu":
        raise KernelShapeError(f"{name} and the parameters must be CPU tensors")


def _prepare(owner: Any, kind: str, named: dict[str, torch.Tensor], params: tuple) -> _Entry:
    """Check the inputs (raising KernelShapeError) and return the cached model."""
    for name, t in named.items():
        _check_torch(name, t, list(params))
    if not all(p.is_contiguous() for p in params):
        raise KernelShapeError("the parameter tensors must be contiguous")
    return _entry(owner, kind, params)


def _begin(
    ctx: Any, owner: Any, kind: str, named: dict[str, torch.Tensor], params: tuple, keep=False
) -> _Entry:
    """A forward's start: the checks, the cached model, and its workspace marked as this call's pass
    (kept for this call's backward when ``keep``)."""
    e = _prepare(owner, kind, named, params)
    ctx.entry, ctx.token = e, (object() if keep else None)
    e.take(next(iter(named.values())).shape[1], ctx.token)
    return e


def _resume(ctx: Any, n_states: int) -> tuple[_Entry, bool]:
    """A backward's start: the forward's model with zeroed gradient buffers, and whether its workspace
    still holds the forward's network pass."""
    ctx.entry.new_grads()
    return ctx.entry, ctx.entry.release(n_states, ctx.token)


def _keep(params: list[torch.Tensor], *inputs: torch.Tensor) -> bool:
    """Whether autograd will run a backward for this call (then its network pass is kept)."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in (*params, *inputs))


class _DerivFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, owner: Any, kind: str, keep: bool, x, v, tau, *params):
        x, v, tau = x.contiguous(), v.contiguous(), tau.contiguous()
        with _shape_errors():
            e = _begin(ctx, owner, kind, {"q": x, "v": v, "tau": tau}, params, keep)
            dx, dv = torch.empty_like(x), torch.empty_like(x)
            e.model.check_state("q", _wp(x))
            e.model.deriv(_wp(x), _wp(v), _wp(tau), _wp(dx), _wp(dv), keep=keep)
        ctx.save_for_backward(x, v, tau, dv, *params)  # the weights: torch refuses a changed one
        return dx, dv

    @staticmethod
    def backward(ctx: Any, adj_dx: torch.Tensor | None, adj_dv: torch.Tensor | None):
        x, v, tau, dv, *_ = ctx.saved_tensors
        e, reuse = _resume(ctx, x.shape[1])
        ax, av, at = torch.zeros_like(x), torch.zeros_like(x), torch.zeros_like(x)
        adx = None if adj_dx is None else _wp(adj_dx.contiguous())
        adv = None if adj_dv is None else _wp(adj_dv.contiguous())
        e.model.deriv_vjp(_wp(x), _wp(v), _wp(tau), _wp(dv), adx, adv, _wp(ax), _wp(av), _wp(at), reuse=reuse)
        return None, None, None, ax, av, at, *e.grads_out()


class _InverseFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, owner: Any, kind: str, q, v, a, *params):
        q, v, a = q.contiguous(), v.contiguous(), a.contiguous()
        with _shape_errors():
            e = _begin(ctx, owner, kind, {"q": q, "v": v, "a": a}, params)
            tau = torch.empty_like(q)
            e.model.check_state("q", _wp(q))
            e.model.inverse(_wp(q), _wp(v), _wp(a), _wp(tau))
        ctx.save_for_backward(q, v, a, *params)
        return tau

    @staticmethod
    def backward(ctx: Any, adj_tau: torch.Tensor):
        q, v, a, *_ = ctx.saved_tensors
        e, _ = _resume(ctx, q.shape[1])
        aq, av, aa = torch.zeros_like(q), torch.zeros_like(q), torch.zeros_like(q)
        e.model.inverse_vjp(_wp(q), _wp(v), _wp(a), _wp(adj_tau.contiguous()), _wp(aq), _wp(av), _wp(aa))
        return None, None, aq, av, aa, *e.grads_out()


class _InverseForwardFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, owner: Any, keep: bool, q, qd, qdd, tau, *params):
        q, qd, qdd, tau = q.contiguous(), qd.contiguous(), qdd.contiguous(), tau.contiguous()
        with _shape_errors():
            e = _begin(ctx, owner, "lagrangian", {"q": q, "qd": qd, "qdd": qdd, "tau": tau}, params, keep)
            tau_hat, qdd_hat = torch.empty_like(q), torch.empty_like(q)
            e.model.check_state("q", _wp(q))
            e.model.inverse_forward(_wp(q), _wp(qd), _wp(qdd), _wp(tau), _wp(tau_hat), _wp(qdd_hat))
        ctx.save_for_backward(q, qd, qdd, qdd_hat, *params)
        return tau_hat, qdd_hat

    @staticmethod
    def backward(ctx: Any, adj_tau_hat: torch.Tensor | None, adj_qdd_hat: torch.Tensor | None):
        q, qd, qdd, qdd_hat, *_ = ctx.saved_tensors
        e, reuse = _resume(ctx, q.shape[1])
        adj = [torch.zeros_like(q) if t is None else t.contiguous() for t in (adj_tau_hat, adj_qdd_hat)]
        out = [torch.zeros_like(q) for _ in range(4)]  # q, qd, qdd, tau
        ins = [_wp(t) for t in (q, qd, qdd, qdd_hat, *adj, *out)]
        e.model.inverse_forward_vjp(*ins, reuse=reuse)
        return None, None, *out, *e.grads_out()


class _RolloutFn(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any,
        owner: Any,
        kind: str,
        dt: float,
        substeps: int,
        method: str,
        keep: bool,
        x0,
        v0,
        tau,
        *params,
    ):
        x0, v0, tau = x0.contiguous(), v0.contiguous(), tau.contiguous()
        with _shape_errors():
            e = _begin(ctx, owner, kind, {"x0": x0, "v0": v0, "tau": tau}, params)
            xs, vs = _wp_rollout(e.model, _wp(x0), _wp(v0), _wp(tau), dt, substeps, method, tape=keep)
        xs_t, vs_t = wp.to_torch(xs), wp.to_torch(vs)
        ctx.traj = (xs, vs)  # the arrays the tape knows (rollout_vjp matches them)
        ctx.dt, ctx.substeps, ctx.method = dt, substeps, method
        ctx.save_for_backward(tau, *params)
        return xs_t, vs_t

    @staticmethod
    def backward(ctx: Any, adj_xs: torch.Tensor | None, adj_vs: torch.Tensor | None):
        tau, *_ = ctx.saved_tensors
        xs, vs = ctx.traj
        shape = tuple(xs.shape)
        adj_xs = torch.zeros(shape, dtype=tau.dtype) if adj_xs is None else adj_xs.contiguous()
        adj_vs = torch.zeros(shape, dtype=tau.dtype) if adj_vs is None else adj_vs.contiguous()
        e, _ = _resume(ctx, shape[1])
        a0, b0, at = _wp_rollout_vjp(
            e.model, _wp(tau), ctx.dt, xs, vs, _wp(adj_xs), _wp(adj_vs), ctx.substeps, ctx.method
        )
        grads = e.grads_out()
        return None, None, None, None, None, None, wp.to_torch(a0), wp.to_torch(b0), wp.to_torch(at), *grads


def warp_forward(
    model: Any, x: torch.Tensor, v: torch.Tensor, tau: torch.Tensor, kind: str | None = None
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Lagrangian: qdd [S, B, n]; Hamiltonian: (qdot, pdot). Differentiable w.r.t. all inputs/weights."""
    k, params = model_kind(model, kind), _params(model)
    dx, dv = _DerivFn.apply(model, k, _keep(params, x, v, tau), x, v, tau, *params)
    return dv if k == "lagrangian" else (dx, dv)


def warp_inverse(
    model: Any, q: torch.Tensor, v: torch.Tensor, a: torch.Tensor, kind: str | None = None
) -> torch.Tensor:
    """Inverse model tau [S, B, n] from (q, qd, qdd) or, Hamiltonian, (q, p, pdot)."""
    return _InverseFn.apply(model, model_kind(model, kind), q, v, a, *_params(model))


def warp_inverse_forward(
    model: Any, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, tau: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The structured Lagrangian's (tau_hat = f^-1(q, qd, qdd), qdd_hat = f(q, qd, tau)), each
    [S, B, n], from one network pass (and one network adjoint in the backward)."""
    if model_kind(model) != "lagrangian":
        raise ValueError("warp_inverse_forward needs a structured Lagrangian model")
    params = _params(model)
    keep = _keep(params, q, qd, qdd, tau)
    with _shape_errors():
        return _InverseForwardFn.apply(model, keep, q, qd, qdd, tau, *params)


def warp_rollout(
    model: Any,
    x0: torch.Tensor,
    v0: torch.Tensor,
    tau: torch.Tensor,
    dt: float,
    substeps: int = 1,
    method: str = "rk4",
    kind: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Trajectory (x, v), each [S, B, T+1, n], for ZOH torque tau [S, B, T, n] (see warp_kernels.rollout)."""
    k, params = model_kind(model, kind), _params(model)
    keep = _keep(params, x0, v0, tau)
    args = (model, k, float(dt), int(substeps), method, keep, x0, v0, tau, *params)
    return _RolloutFn.apply(*args)


def multi_step_loss(
    model: Any,
    x0: torch.Tensor,
    v0: torch.Tensor,
    tau: torch.Tensor,
    x_target: torch.Tensor,
    v_target: torch.Tensor,
    dt: float,
    substeps: int = 1,
    method: str = "rk4",
    kind: str | None = None,
) -> torch.Tensor:
    """Mean squared state error over steps 1..T of a rollout, per seed: [S] (sum it to train).

    x_target, v_target: [S, B, T, n] (the observed states after each step)."""
    xs, vs = warp_rollout(model, x0, v0, tau, dt, substeps, method, kind)
    err = (xs[:, :, 1:] - x_target) ** 2 + (vs[:, :, 1:] - v_target) ** 2
    return err.mean(dim=(1, 2, 3))
