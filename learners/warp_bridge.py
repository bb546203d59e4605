"""torch.autograd.Functions over the Warp kernels of ``warp_kernels`` (zero-copy, CPU).

A torch module holding the stacked weights (anything with ``.spec: MLPSpec`` and
``.params: {name: Tensor [S, ...]}`` in the ``learners.reference`` layout, e.g.
``StructuredLagrangianRef``) gets ``.grad`` from the hand-written Warp adjoints:

    qdd = warp_forward(model, q, qd, tau)            # Lagrangian  [S, B, n]
    qdot, pdot = warp_forward(model, q, p, tau)      # Hamiltonian
    tau = warp_inverse(model, q, qd, qdd)
    xs, vs = warp_rollout(model, x0, v0, tau_seq, dt, substeps=1, method="rk4")  # [S, B, T+1, n]
    loss = multi_step_loss(model, x0, v0, tau_seq, x_target, v_target, dt)

The kind ("lagrangian" / "hamiltonian") is taken from ``model.kind`` if present, otherwise from
the reference class, or passed explicitly. Bad shapes raise ``sim.errors.ShapeError``.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch
import warp as wp

from warp_kernels.errors import KernelShapeError
from warp_kernels.rollout import rollout as _wp_rollout
from warp_kernels.rollout import rollout_vjp as _wp_rollout_vjp
from warp_kernels.spec import MLPSpec, param_names
from warp_kernels.structured import StructuredModel

__all__ = ["model_kind", "multi_step_loss", "warp_forward", "warp_inverse", "warp_model", "warp_rollout"]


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
    """A ``StructuredModel`` viewing torch tensors (params in ``param_names(spec)`` order)."""
    names = param_names(spec)
    if len(params) != len(names):
        raise KernelShapeError(f"expected {len(names)} parameter tensors, got {len(params)}")
    wgrads = None if grads is None else {k: _wp(g) for k, g in zip(names, grads, strict=True)}
    return StructuredModel(spec, {k: _wp(p) for k, p in zip(names, params, strict=True)}, kind, wgrads)


def _params(model: Any) -> list[torch.Tensor]:
    return [model.params[k] for k in param_names(model.spec)]


def _check_torch(name: str, t: torch.Tensor, params: list[torch.Tensor]) -> None:
    if t.dtype != params[0].dtype:
        raise KernelShapeError(f"{name} must have dtype {params[0].dtype}, got {t.dtype}")
    if t.device.type != "cpu" or params[0].device.type != "cpu":
        raise KernelShapeError(f"{name} and the parameters must be CPU tensors")


def _grad_buffers(params: tuple[torch.Tensor, ...]) -> list[torch.Tensor]:
    return [torch.zeros_like(p, memory_format=torch.contiguous_format) for p in params]


class _DerivFn(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any, spec: MLPSpec, kind: str, x: torch.Tensor, v: torch.Tensor, tau: torch.Tensor, *params
    ):
        x, v, tau = x.contiguous(), v.contiguous(), tau.contiguous()
        with _shape_errors():
            for name, t in (("q", x), ("v", v), ("tau", tau)):
                _check_torch(name, t, list(params))
            m = warp_model(spec, kind, list(params))
            dx, dv = torch.empty_like(x), torch.empty_like(x)
            m.check_state("q", _wp(x))
            m.deriv(_wp(x), _wp(v), _wp(tau), _wp(dx), _wp(dv))
        ctx.spec, ctx.kind = spec, kind
        ctx.save_for_backward(x, v, tau, dv, *params)
        return dx, dv

    @staticmethod
    def backward(ctx: Any, adj_dx: torch.Tensor | None, adj_dv: torch.Tensor | None):
        x, v, tau, dv, *params = ctx.saved_tensors
        grads = _grad_buffers(tuple(params))
        m = warp_model(ctx.spec, ctx.kind, params, grads)
        ax, av, at = torch.zeros_like(x), torch.zeros_like(x), torch.zeros_like(x)
        adx = None if adj_dx is None else _wp(adj_dx)
        adv = None if adj_dv is None else _wp(adj_dv)
        m.deriv_vjp(_wp(x), _wp(v), _wp(tau), _wp(dv), adx, adv, _wp(ax), _wp(av), _wp(at))
        return None, None, ax, av, at, *grads


class _InverseFn(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any, spec: MLPSpec, kind: str, q: torch.Tensor, v: torch.Tensor, a: torch.Tensor, *params
    ):
        q, v, a = q.contiguous(), v.contiguous(), a.contiguous()
        with _shape_errors():
            for name, t in (("q", q), ("v", v), ("a", a)):
                _check_torch(name, t, list(params))
            m = warp_model(spec, kind, list(params))
            tau = torch.empty_like(q)
            m.check_state("q", _wp(q))
            m.inverse(_wp(q), _wp(v), _wp(a), _wp(tau))
        ctx.spec, ctx.kind = spec, kind
        ctx.save_for_backward(q, v, a, *params)
        return tau

    @staticmethod
    def backward(ctx: Any, adj_tau: torch.Tensor):
        q, v, a, *params = ctx.saved_tensors
        grads = _grad_buffers(tuple(params))
        m = warp_model(ctx.spec, ctx.kind, params, grads)
        aq, av, aa = torch.zeros_like(q), torch.zeros_like(q), torch.zeros_like(q)
        m.inverse_vjp(_wp(q), _wp(v), _wp(a), _wp(adj_tau), _wp(aq), _wp(av), _wp(aa))
        return None, None, aq, av, aa, *grads


class _RolloutFn(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any,
        spec: MLPSpec,
        kind: str,
        dt: float,
        substeps: int,
        method: str,
        x0: torch.Tensor,
        v0: torch.Tensor,
        tau: torch.Tensor,
        *params,
    ):
        x0, v0, tau = x0.contiguous(), v0.contiguous(), tau.contiguous()
        with _shape_errors():
            for name, t in (("x0", x0), ("v0", v0), ("tau", tau)):
                _check_torch(name, t, list(params))
            m = warp_model(spec, kind, list(params))
            xs, vs = _wp_rollout(m, _wp(x0), _wp(v0), _wp(tau), dt, substeps, method)
        xs_t, vs_t = wp.to_torch(xs), wp.to_torch(vs)
        ctx.spec, ctx.kind, ctx.dt, ctx.substeps, ctx.method = spec, kind, dt, substeps, method
        ctx.save_for_backward(tau, xs_t, vs_t, *params)
        return xs_t, vs_t

    @staticmethod
    def backward(ctx: Any, adj_xs: torch.Tensor | None, adj_vs: torch.Tensor | None):
        tau, xs, vs, *params = ctx.saved_tensors
        adj_xs = torch.zeros_like(xs) if adj_xs is None else adj_xs.contiguous()
        adj_vs = torch.zeros_like(vs) if adj_vs is None else adj_vs.contiguous()
        grads = _grad_buffers(tuple(params))
        m = warp_model(ctx.spec, ctx.kind, params, grads)
        a0, b0, at = _wp_rollout_vjp(
            m, _wp(tau), ctx.dt, _wp(xs), _wp(vs), _wp(adj_xs), _wp(adj_vs), ctx.substeps, ctx.method
        )
        return None, None, None, None, None, wp.to_torch(a0), wp.to_torch(b0), wp.to_torch(at), *grads


def warp_forward(
    model: Any, x: torch.Tensor, v: torch.Tensor, tau: torch.Tensor, kind: str | None = None
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Lagrangian: qdd [S, B, n]; Hamiltonian: (qdot, pdot). Differentiable w.r.t. all inputs/weights."""
    k = model_kind(model, kind)
    dx, dv = _DerivFn.apply(model.spec, k, x, v, tau, *_params(model))
    return dv if k == "lagrangian" else (dx, dv)


def warp_inverse(
    model: Any, q: torch.Tensor, v: torch.Tensor, a: torch.Tensor, kind: str | None = None
) -> torch.Tensor:
    """Inverse model tau [S, B, n] from (q, qd, qdd) or, Hamiltonian, (q, p, pdot)."""
    return _InverseFn.apply(model.spec, model_kind(model, kind), q, v, a, *_params(model))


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
    k = model_kind(model, kind)
    return _RolloutFn.apply(model.spec, k, float(dt), int(substeps), method, x0, v0, tau, *_params(model))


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
